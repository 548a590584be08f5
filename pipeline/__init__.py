"""The pipeline stages, one module per Make target, with config profiles and artifact I/O."""
