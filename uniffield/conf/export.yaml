# uniffield export: write a scene (by default a synthetic one) in a real-data layout.
defaults:
  - dataset: synthetic
  - _self_
  - experiment: null
  - debug: null
  - override hydra/job_logging: uniffield

out: runs/export/${now:%Y-%m-%d_%H-%M-%S}  # run directory; the export goes to out/<layout>
layout: scannet       # scannet, tum, sevenscenes, redwood, replica, folder
stride: 1             # export every stride-th frame
max_frames: null      # unused by export; kept so that debug configs compose
gt_mesh: true         # also write the scene's ground-truth mesh as out/gt_mesh.ply (when it has one)
progress: true
options: null         # layout-specific keywords (docs/data.md), e.g. options={color_format:jpg}

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: export
    chdir: false
