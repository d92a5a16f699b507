# uniffield demo: the main job. An unseen synthetic test scene streamed into the learned field of
# the shipped checkpoint twice, from sparse and from dense views, each beside classical fusion of
# the same frames and scored on held-out views; meshes coloured by rgb and by each uncertainty,
# held-out panels, the saved field, metrics.json per run, summary.json.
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
  views: 3            # dense/: novel-view panels of every head (feature PCA, each uncertainty)

eval:
  panels: 3
  baseline: true      # classical fusion of the same frames beside the learned field

demo:
  reference_every: 6  # sparse/: every 6th frame integrated (10 of 60), the other 50 held out
  holdout_every: 5    # dense/: every frame but each 5th (48 of 60), the other 12 held out
  query: auto         # query/: a language query of the dense field (a text; auto: the class of
                      # the scene's largest object; null: none)

hydra:
  job:
    name: demo
