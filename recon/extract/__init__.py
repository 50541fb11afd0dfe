"""Isosurface extraction: our own marching cubes.

* :func:`recon.extract.marching_cubes.marching_cubes` -- the public entry point
  (also ``recon.marching_cubes``).
* :mod:`recon.extract.tables` -- the case table, derived from the 14 canonical
  configurations, and the cube's corner / edge / face numbering.
* :mod:`recon.extract._kernels` -- numba kernels; ``cell_case`` and
  ``emit_cell`` are the per-cell kernel other drivers (an octree) reuse.
"""
