"""The CCW-Net method, domain-free: concept module, heads, attribution, mediation, trainer."""
