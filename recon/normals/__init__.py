"""Normals: PCA estimation (`estimate`) and consistent orientation (`orient`)."""

from recon.normals.estimate import complete_normals, estimate_normals
from recon.normals.orient import orient_normals

__all__ = ["complete_normals", "estimate_normals", "orient_normals"]
