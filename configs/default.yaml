# recon default preset: a good mesh of a typical scan in seconds.
# Every key is optional (missing keys keep the built-in defaults); an unknown key is an error.

input:
  allow_outside_conf: false   # let a .conf name scans outside its own folder (after links and '..')

clean:
  merge_duplicates: true      # merge points with exactly equal coordinates
  voxel_size: null            # voxel downsampling cell size in world units (null = off)
  outlier_k: null             # neighbours for statistical outlier removal (null = off)
  outlier_std_ratio: 2.0      # outlier if mean neighbour distance > mean + ratio * std
  far_outlier_factor: 20.0    # drop stray points (<= 1%) farther than this many 1-99% box diagonals (null = off)

normals:
  k: 16                       # neighbours for PCA normals and for the orientation graph
  reestimate: false           # re-estimate even when the file has normals (zero/NaN ones always are)
  orientation: auto           # auto | viewpoint | mst | keep

grid:
  kind: regular               # regular: dense grid, distance evaluated only near the data | octree
  resolution: 256             # cells along the longest side of the padded bounding box
  depth: null                 # octree: 2**depth cells along the longest side (null = from resolution)
  voxel_size: null            # world units; overrides resolution when set
  max_memory_gb: null         # refuse runs predicted to need more (null = half of available memory)

sdf:
  method: simls               # hoppe (nearest tangent plane) | imls (weighted average) | simls (imls, bias-cancelled)
  k: 8                        # neighbours for the sampling-spacing estimate (sets band and imls width)
  band: null                  # data-proximity band in world units (null = from the sampling density)
  adaptive_sigma: true        # widen the imls Gaussian where samples are sparser (never narrower than global)
  close_holes: false          # seal data holes wider than the band (watertight, less faithful there)

trim:
  enabled: true               # remove flaps extending an open mesh beyond its data (closed meshes untouched)
  radius: 1.0                 # a vertex is supported within this many sampling spacings of a sample
  min_fragment_area: 50.0     # drop open pieces under this many squared spacings (rim debris; 0 keeps all)

validation:
  compare_skimage: true       # extract the same grid with scikit-image; report Hausdorff and area difference
  topology: true              # manifold / watertightness checks

output:
  write_report: true          # write <mesh stem>.report.json beside the mesh
  colors: true                # vertex colours from the input's (when it has them), with the field's weights
  normals: true               # vertex normals from the field's gradient, outward, unit
  quality: true               # per-vertex sample_distance and sample_density (PLY properties)
  precision: float32          # written positions: float32 | float64
