# uniffield demo: the whole pipeline on an unseen synthetic test scene.
defaults:
  - fuse
  - _self_

dataset:
  split: test
  scene: 0

render:
  views: 3            # novel views: ground truth | ours | depth | depth error, as PNG

hydra:
  job:
    name: demo
