"""Frozen base policies and their cached action chunks (Zarr)."""
