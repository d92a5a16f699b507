# uniffield fuse: stream a scene's RGB-D frames into a volume backend, extract and score the mesh.
defaults:
  - dataset: synthetic
  - backend: dense
  - renderer: mesh
  - uncertainty: heteroscedastic  # the learned field's method: mc_dropout, ensemble, indicator_only, random
  - _self_
  - experiment: null
  - debug: null
  - override hydra/job_logging: uniffield

out: runs/fuse/${now:%Y-%m-%d_%H-%M-%S}  # run directory (outputs, metrics.json)
device: cpu           # torch device of the volumes (cpu, cuda)
threads: auto         # torch CPU threads: auto (the cores other processes leave free, re-checked as
                      # frames stream; uniffield/threads.py), a number, or null (torch's default)
max_frames: null      # stop after this many frames (null: all)
stride: 1             # use every stride-th frame of the scene
strict: false         # true: the first bad frame is an error; false: skipped, warned and counted
progress: true        # progress bar
seed: 0

model:                # the learned field (null checkpoint: classical fusion with the backend)
  checkpoint: null    # a trained .ckpt, "shipped" (checkpoints/synthetic_small, 8 cm) or
                      # "shipped_4cm" (checkpoints/mixed_4cm); set: the frames go into a
                      # FeatureField, saved as field.uff
  voxel_size: null    # metres; null: the checkpoint's training voxel size (grid.voxel_size is
                      # then not used)
  mode: lazy          # lazy (exact, refines what changed) | average (the paper's running average)
  dtype: float32      # storage of the running statistics: float32 | float16
  clip: z             # backend=sparse (the field on blocks): where frames fuse: none (anywhere),
                      # z (within the grid's height; the map grows sideways), grid (its box)
  allocate: frustum   # backend=sparse: the blocks a frame allocates: frustum (the dense field's
                      # voxels, the same outputs) | observed (where its depth observes: memory
                      # follows the observed space; features behind surfaces are not kept)
  mesh_extend: 0      # mesh this many voxels past the observed ones, outside every view (learned completion)
  image_size: trained # the size the encoder sees frames at: trained (the checkpoint's training
                      # images, e.g. 160x120), native (as read) or [W, H]; depth fuses as read
  prior_weight: auto  # do-no-harm gate: the network's TSDF counts as this many depth observations
                      # next to the fused prior's; auto: the checkpoint's (1 for checkpoints from
                      # before the gate), null: off
  prior_weight_rgb: auto  # the same for the colour (auto: the checkpoint's; off for old ones)
  teacher_fusion:     # the teacher's features fused onto the observed surface, blended into the
                      # feature head's answers (docs/queries.md): what language queries use
    enabled: auto     # auto: where the teacher runs on the frames (an ONNX teacher; the label
                      # teacher on labelled synthetic scenes); true (an error if it cannot); false
    subdivide: 2      # fusion voxels per field voxel edge (4 cm under an 8 cm field)
    voxel_size: null  # the fusion voxel in metres instead (it must divide the field's), e.g. 0.02
    prior_count: 0.0  # fused points that weigh as much as the network's feature in the blend
                      # (0: the fused feature wherever one is near, the network's elsewhere)
    stride: null      # depth pixel step per frame; null: about 20000 points per frame
    teacher: null     # keys over the checkpoint's teacher for the fused features; null: as it is;
                      # 'model.teacher_fusion.teacher={reference_width:640}': the label teacher at
                      # MaskCLIP's grid of a 640-wide frame (docs/queries.md); another name:
                      # that teacher (of the checkpoint teacher's space)
  view_colour:        # rendered colour from the integrated frames that see the rendered surface
                      # (uniffield.rendering.views, docs/field.md "Colour from the views")
    views: 8          # frames blended per view (the nearest cameras); 0: the colour head's alone
    width: 320        # frames are kept resized to this width (colour and depth; ~0.5 MB a frame)
    depth_tolerance: 0.1  # a frame sees a point where its depth there is within this fraction
    max_frames: 1000  # at most this many kept; when full, every second one goes (spread stays even)
    tsdf_views: 64    # u_tsdf: the TSDF spread of this many nearest frames at the surface (docs/uncertainty.md)
  uncertainty:        # rendered u_depth, u_rgb_total: the surface's position error propagated (docs/uncertainty.md)
    depth_noise: [0.0012, 0.0019, 0.4]  # sensor depth noise sigma(z) = a + b max(z - z0, 0)^2 m (Kinect v1); [0, 0, 0]: none
    tsdf_scale: 0.0   # weight of the network's TSDF variance (0: left out; bench/uncertainty_calibration.py measures it)
    rgb_scale: 0.0    # weight of the network's colour variance (0: left out)
    position_voxels: 1.0  # sideways position error of the surface, voxels
    min_slope: 0.02   # floor of the signed distance's slope along a ray
    curvature_scale: 1.0  # weight of the discretisation error (the sagitta kappa voxel^2 / 8 of a curved surface)
    view_error_deg: 0.5  # how far off a rendered camera may be, degrees (<= 10): the largest depth jump within it counts

grid:
  voxel_size: 0.04    # metres
  origin: null        # [x, y, z] of voxel (0,0,0)'s corner; null: from the scene bounds
  dims: null          # [X, Y, Z]; null: fitted to the bounds
  margin: 0.1         # metres added around automatic bounds
  percentile: 0.5     # robust bounds from depth: [p, 100 - p] percentiles of the points
  bounds_frames: 50   # at most this many frames are read to estimate bounds
  multiple_of: 8      # round dims up to a multiple (networks with down-sampling)
  memory_budget_gb: 8.0  # refuse grids whose volumes would need more

metrics:
  reference: auto     # gt (scene's mesh), open3d (VoxelBlockGrid fusion of the same frames), none; auto: gt if any, else open3d
  threshold: 0.05     # metres, precision / recall / F-score
  sample_spacing: 0.02  # metres, voxel down-sampling of the sampled points
  cull: true          # score against the part of the reference the frames observe (docs/metrics.md)
  reference_weight_threshold: 0.5  # open3d reference: mesh voxels of weight > this (each frame adds 1; 1.0 drops voxels one frame saw)

eval:                 # held-out views: real frames kept out of the fusion as targets (docs/metrics.md)
  holdout_every: 0    # k >= 2: stream frames k-1, 2k-1, ... are not integrated but rendered and scored (0: off)
  reference_every: 0  # r >= 2 (instead): only stream frames 0, r, 2r, ... are integrated (sparse views), all others are scored
  image_scale: 1.0    # held-out views rendered at this fraction of the depth image's size (real images area-downsampled)
  panels: 8           # heldout_XX.png panels for at most this many held-out frames (all are scored)
  baseline: true      # learned path: also fuse the same frames classically on the same grid (mesh_classical.ply, *classical* metrics)

render:
  views: 0            # novel views rendered with the renderer next to the reference (PNG)
  fast: true          # learned field: surface-guided rendering (false: the full VolSDF renderer)

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: fuse
    chdir: false
