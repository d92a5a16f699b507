# uniffield train: fit the UniFField model on many scenes (Lightning).
defaults:
  - dataset: synthetic
  - encoder: cnn_small
  - refiner: unet3d
  - head: mlp
  - teacher: label_embedding
  - renderer: volsdf
  - uncertainty: heteroscedastic
  - trainer: cpu
  - _self_
  - experiment: null
  - debug: null
  - override hydra/job_logging: uniffield

out: runs/train/${now:%Y-%m-%d_%H-%M-%S}  # run directory (checkpoints/, logs/, metrics.json)
seed: 0
resume: null          # a checkpoint to resume from (last.ckpt of an earlier run)
init_from: null       # start from this checkpoint's weights (fine-tuning: new optimiser, step 0)
ema_decay: 0.0        # validate and save an exponential moving average of the weights (0: off)
checkpoint_every: 0   # also keep the newest checkpoints/step-*.ckpt every N steps (0: off)
progress: true
debug_weight_digest: false  # every rank writes weights_rank<r>.sha256 at the end (DDP checks)
max_frames: null      # unused by training; kept so that debug configs compose

model:
  depth_guidance: true   # fuse the input depth into V_d (false: the ablation without it)
  guidance_prior: true   # with depth guidance: V_d also holds the fused colour, and the rgb and
                         # TSDF heads refine the fused colour and TSDF (residual) instead of
                         # decoding from nothing
  truncation: 3.0        # voxels
  depth_min: 0.1         # metres
  depth_max: 5.0         # metres
  indicator_groups: 1    # variance channel groups in V_u
  unobserved_tsdf: 0.5   # V_d (and the TSDF prior) where no reference frame saw the voxel: not 1,
                         # which saturates the prior and keeps voxels behind surfaces "free"
  occluded_tsdf: null    # V_d where a reference frame looked but no depth reached (behind an
                         # observed surface), e.g. -1 (solid); null: as unobserved
  image_size: null       # [W, H] the encoder sees frames at (resized); null: as the data gives them
  prior_weight: null     # do-no-harm gate: the network's TSDF counts as this many depth
                         # observations next to the fused prior's (null: no gate)
  prior_weight_rgb: same # the colour's gate: same (as prior_weight), null (none) or a number

data:
  train_scenes: 8        # synthetic train scenes 0..N-1
  val_scenes: 2          # synthetic val scenes 0..N-1
  samples_per_scene: 4   # samples (frame subsets, crops) per scene per epoch
  m_ref: 10              # reference frames building the volumes
  m_tgt: 2               # target frames rendered per step
  n_rays: 256            # rays per target frame
  voxel_size: 0.08       # metres
  crop: [40, 40, 32]     # training crop of the scene grid in voxels (null: the full grid)
  num_workers: 0
  scene_overrides:       # merged into the dataset config of training / validation scenes
    num_frames: 30
    width: 160
    height: 120
  real: []               # real scans trained on next to the synthetic scenes, each a dataset
                         # config, e.g. {name: tum, root: PATH} (no labels: no feature loss)
  real_fraction: 0.0     # share of the training samples drawn from data.real (0..1)
  val_real: []           # real scans validated on (one full-grid sample each), after val_scenes
  image_size: null       # [W, H]: every frame of a sample resized to it (null: as read)
  real_ref_spacing: 0    # real scans: chosen frames at least this many frames apart (0: any)
  real_gt_depth_max: 3.0 # real scans: depth cap (m) of the fused ground-truth TSDF (Atlas: 3)

loss:
  rgb: 1.0
  feature: 0.5
  tsdf: 1.0              # TSDF at the ray samples
  tsdf_voxels: 1.0       # TSDF at random points of observed voxels of the crop
  tsdf_voxel_samples: 2048  # points per step for tsdf_voxels (half of them near the surface)
  depth: 0.0             # the rendered u_tsdf against the target rays' depth error (in truncations;
                         # the depth detached: only the log-variances learn from it)

optim:
  lr: 1.0e-3
  weight_decay: 0.0
  trainable: null        # module prefixes to train, the rest frozen (and in eval mode); e.g.
                         # [heads.feature]: the feature head alone (colour and TSDF unchanged)

grid:                  # kept so that debug configs compose; training uses data.voxel_size
  voxel_size: 0.08
render:
  views: 0

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: train
    chdir: false
