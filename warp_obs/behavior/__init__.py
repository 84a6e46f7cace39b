"""BEHAVIOR-1K's dataset I/O on top of the core functions: its video encodings (writers and the
seed's loaders), its episode layout, and the offline job that turns episodes into fused point
clouds (plain workers sharing an output folder, or a Ray cluster)."""
