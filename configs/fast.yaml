# recon fast preset: a quick preview (coarser grid, fewer neighbours, no scikit-image cross-check).
normals:
  k: 10
grid:
  resolution: 128
sdf:
  method: hoppe
validation:
  compare_skimage: false
