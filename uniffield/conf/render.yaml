# uniffield render field=<file.uff> camera=<cameras.json[:index]>: render a saved learned field.
defaults:
  - _self_
  - override hydra/job_logging: uniffield

field: null           # a field file written by `uniffield fuse model.checkpoint=...` (field.uff)
camera: null          # a JSON camera or list of cameras (cameras.json of a fuse run); file:<i> picks one
layers: [rgb, depth, feature, u_rgb, u_feature, u_tsdf]
width: null           # render at another resolution (intrinsics scaled); null: the camera's
height: null
fast: true            # surface-guided rendering (false: the full VolSDF renderer)
device: cpu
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
