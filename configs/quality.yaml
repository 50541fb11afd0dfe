# recon quality preset: a fine grid and a smoother distance, for final meshes.
normals:
  k: 24
grid:
  resolution: 384
sdf:
  method: simls
