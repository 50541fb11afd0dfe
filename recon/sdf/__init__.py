"""Signed distance to oriented samples: band-limited, on a regular grid (``grid.py``)."""

from recon.sdf.grid import METHODS, SDFGrid, estimate_spacing, grid_geometry, resolve_sign, sample_sdf

__all__ = ["METHODS", "SDFGrid", "estimate_spacing", "grid_geometry", "resolve_sign", "sample_sdf"]
