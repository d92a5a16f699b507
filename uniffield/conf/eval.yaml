# uniffield eval: the paper's evaluation of a checkpoint and an uncertainty method on unseen
# synthetic test scenes (docs/evaluation.md). Writes metrics.json (flat keys), curves.json,
# tables.md / *.csv, scenes/*.json (per scene, as they finish: a rerun skips them) and pictures.
#   uniffield eval model.checkpoint=shipped dataset=synthetic dataset.split=test eval.scenes=10 \
#       eval.m_ref=10 uncertainty=mc_dropout out=runs/eval-mc
#   uniffield eval -m uncertainty=heteroscedastic,mc_dropout,ensemble,indicator_only,random \
#       eval.m_ref=10,25,50 out=runs/eval-sweep      # then: uniffield report runs/eval-sweep
defaults:
  - fuse
  - _self_

out: runs/eval/${now:%Y-%m-%d_%H-%M-%S}
progress: true        # a progress bar over the scenes

dataset:
  split: test

model:
  checkpoint: shipped

eval:
  scenes: 10          # synthetic test scenes first_scene .. first_scene + scenes - 1
  first_scene: 0
  m_ref: 10           # reference frames per scene, evenly spaced along the scan
  targets: 3          # target views per scene, evenly spaced among the other frames
  fast: true          # surface-guided render (19x faster; false: the model's VolSDF renderer, docs/evaluation.md)
  pictures: 3         # error / uncertainty maps of the first scene's first views (0: none)
  volume: true        # score the decoded TSDF and its uncertainty at every voxel (3D)
  propagated: true    # also score the propagated u_rgb_total and u_depth (docs/uncertainty.md)
  resume: true        # skip the scenes whose scenes/<name>.json exists
  synthetic:          # the synthetic scenes as the shipped checkpoints trained on them; a
    num_frames: 60    # dataset.<key>=... on the command line wins over these
    width: 160
    height: 120
    noise: true       # the references' depth has sensor noise; targets are scored against
                      # the exact depth (the same scene rendered without noise)
  panels: 0

hydra:
  job:
    name: eval
