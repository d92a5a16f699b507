# uniffield mesh field=<file.uff> [color=rgb]: the decoded-TSDF mesh of a saved learned field.
defaults:
  - uncertainty: heteroscedastic  # mc_dropout, indicator_only, random (ensemble: fuse)
  - _self_
  - override hydra/job_logging: uniffield

field: null           # a field file written by `uniffield fuse model.checkpoint=...` (field.uff)
color: rgb            # rgb | u_tsdf | u_rgb | u_feature, or a list: [rgb,u_tsdf]
extend: 0             # also mesh this many voxels beyond the observed ones, outside every view (learned completion)
device: cpu
threads: auto         # torch CPU threads: auto (the cores other processes leave free, re-checked as
                      # frames stream; uniffield/threads.py), a number, or null (torch's default)
out: runs/mesh/${now:%Y-%m-%d_%H-%M-%S}
progress: true

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: mesh
    chdir: false
