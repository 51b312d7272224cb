"""Loaders and writers for recordings and trajectory files."""
