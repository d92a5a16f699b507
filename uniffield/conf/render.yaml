# uniffield render field=<file.uff> camera=<cameras.json[:index]>: render a saved learned field.
defaults:
  - uncertainty: heteroscedastic  # mc_dropout, indicator_only, random (ensemble: fuse)
  - _self_
  - override hydra/job_logging: uniffield

field: null           # a field file written by `uniffield fuse model.checkpoint=...` (field.uff)
camera: null          # a JSON camera or list of cameras (cameras.json of a fuse run); file:<i> picks one
# Every layer rendered is written as <layer>_<k>.png (the feature layer as the PCA of its features).
# What they cost, one view of the shipped checkpoint's field, 1 CPU thread, 640x480 (160x120):
#   rgb, depth, u_rgb, u_tsdf alone: ~9 s (~0.5 s), mostly the ray march that all layers share;
#   u_feature or feature: ~13 s (~0.9 s), both run the 384-d feature head at every sample;
#   all six: ~15 s (~1.1 s), plus ~0.5 s for the feature PCA picture.
#   Raw .npy: rgb 3.7 MB (230 kB), each one-channel layer 1.2 MB (77 kB), the feature map
#   472 MB float32 / 236 MB float16 (29 / 15 MB); a PNG is 90-180 kB (11-21 kB).
#   u_depth, u_rgb_total (the propagated uncertainties, docs/uncertainty.md): seven decodes of the
#   TSDF and colour heads per pixel with a surface; about 1.1 times the render of the other layers.
# depth is the volume-rendered expected depth; surface_depth (fast: true only) the z-depth of the
# field's surface, its zero crossing (0 where none), the depth heldout/depth_l1 scores
layers: [rgb, depth, feature, u_rgb, u_feature, u_tsdf, u_depth, u_rgb_total]
# layers also written raw, as <layer>_<k>.npy (H x W x C float32; the feature map in
# feature_dtype): the small ones by default; add
# `feature` (raw=[rgb,depth,feature], or raw=all) for the H x W x D feature map, [] for none
raw: [rgb, depth, u_rgb, u_feature, u_tsdf, u_depth, u_rgb_total]
feature_dtype: float16  # dtype of feature_<k>.npy: float16 (half the size; <5e-4 relative error,
                        # ample for cosine similarities) or float32 (exactly as rendered)
width: null           # render at another resolution (intrinsics scaled); null: the camera's
height: null
fast: true            # surface-guided rendering (false: the full VolSDF renderer)
model:
  uncertainty:        # settings of u_depth / u_rgb_total (docs/uncertainty.md), as in fuse;
                      # null: the default (fuse.yaml's model.uncertainty lists them); a field
                      # file does not keep the settings of the fuse run that wrote it
    depth_noise: null # [a, b, z0]: sigma(z) = a + b max(z - z0, 0)^2 m
    tsdf_scale: null
    rgb_scale: null
    position_voxels: null
    min_slope: null
    curvature_scale: null
    view_error_deg: null
device: cpu
threads: auto         # torch CPU threads: auto (the cores other processes leave free, re-checked as
                      # frames stream; uniffield/threads.py), a number, or null (torch's default)
out: runs/render/${now:%Y-%m-%d_%H-%M-%S}
progress: true

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: render
    chdir: false
