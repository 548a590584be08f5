"""The pipeline stages, one module per Make target; they import shared modules, never each other."""
