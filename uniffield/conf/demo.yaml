# uniffield demo: the main job. An unseen synthetic test scene streamed into the learned field of
# the shipped checkpoint; meshes coloured by rgb and by each uncertainty, novel views (rgb, depth,
# feature PCA, the three uncertainty maps beside their error maps), the saved field, metrics.json.
# `uniffield demo model.checkpoint=null` runs the classical fusion pipeline instead.
defaults:
  - fuse
  - _self_

dataset:
  split: test
  scene: 0
  num_frames: 60      # the shipped checkpoint's training resolution and noise
  width: 160
  height: 120
  noise: true

out: runs/demo/${now:%Y-%m-%d_%H-%M-%S}

model:
  checkpoint: shipped

render:
  views: 3

hydra:
  job:
    name: demo
