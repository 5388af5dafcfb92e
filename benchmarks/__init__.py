"""Benchmarks and figure scripts; each runs as ``python benchmarks/NAME.py`` or ``python -m benchmarks.NAME``."""
