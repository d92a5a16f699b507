# uniffield eval: the paper's evaluation of a checkpoint and an uncertainty method on unseen
# synthetic test scenes (docs/evaluation.md). Writes metrics.json (flat keys), curves.json,
# tables.md / *.csv, scenes/*.json (per scene, as they finish: a rerun skips them) and pictures.
#   uniffield eval model.checkpoint=shipped dataset=synthetic dataset.split=test eval.scenes=10 \
#       eval.m_ref=10 uncertainty=mc_dropout out=runs/eval-mc
#   uniffield eval -m uncertainty=heteroscedastic,mc_dropout,ensemble,indicator_only,random \
#       eval.m_ref=10,25,50 out=runs/eval-sweep      # then: uniffield report runs/eval-sweep
# On a recorded scan (any other dataset: sevenscenes, tum, scannet, folder, ...; no labels) the
# run is one scene: the stream's frames (stride, max_frames) split by eval.holdout_every, the
# held-out ones the targets, the mesh scored against the Open3D fusion of all frames
# (metrics.reference_weight_threshold), the classical fusion of the same frames beside it
# (classical_* keys); no feature and no 3D TSDF scores there:
#   uniffield eval model.checkpoint=shipped dataset=sevenscenes \
#       dataset.root=../shared/data/7scenes-redkitchen out=runs/eval-kitchen
defaults:
  - fuse
  - _self_

out: runs/eval/${now:%Y-%m-%d_%H-%M-%S}
progress: true        # a progress bar over the scenes

# (no dataset.split here: synthetic's split is test by default, and the real readers' split,
# where they have one, picks sequences of a scene folder)

model:
  checkpoint: shipped
  teacher_fusion:
    enabled: false    # the evaluation scores the network's own features (the paper's metric);
                      # true: the fused teacher's (what queries use)
  view_colour:
    views: 0          # the network's own colour (the paper's metric); 8: colour from the
                      # integrated frames, as uniffield fuse renders it (docs/field.md)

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
  panels: 0           # (uniffield fuse's held-out panels; uniffield eval draws error_uncertainty.png)
  # recorded scans only (the synthetic scenes ignore these):
  holdout_every: 5    # k >= 2: stream frames k-1, 2k-1, ... are held out as targets, the rest integrated
  reference_every: 0  # r >= 2 instead (with holdout_every=0): only frames 0, r, 2r, ... integrated
  targets_real: 20    # score at most this many held-out frames, evenly spaced (null: all)
  image_scale: 0.5    # targets rendered at this fraction of the depth image (640x480 -> 320x240),
                      # the real colour and depth area-downsampled to it
  baseline: true      # also fuse the integrated frames classically at the same voxel size and
                      # ray-cast that mesh at the targets (classical_psnr, classical_depth_l1,
                      # classical_fscore, on the pixels both render: psnr_common...)

hydra:
  job:
    name: eval
