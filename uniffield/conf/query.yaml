# uniffield query "bottle on the shelf" field=<file.uff> [out=DIR]: where is it? Relevancy of the
# field's features to the query against negatives (LERF), optionally weighted by the field's
# confidence, at the field's surface; the top 3D clusters; 2D relevancy maps (docs/queries.md).
defaults:
  - uncertainty: heteroscedastic  # supplies the weighting's uncertainties: mc_dropout, indicator_only,
                                  # random (ensemble: a field fused with it, not a saved one)
  - text_encoder: null  # unset: the field's teacher's own (its MiniLM and prompt; MaskCLIP's
                        # exported text tower); text_encoder=<name>: that one (its space must be
                        # the teacher's), e.g. text_encoder=onnx_clip_text text_encoder.path=...
  - teacher: null       # the teacher you expect the field to be distilled from (an error if not)
  - _self_
  - override hydra/job_logging: uniffield

text: null            # the query (also the first argument: uniffield query "a red mug" ...)
example: null         # [x, y, z]: query by example instead (the field's feature there), any teacher
field: null           # a field file written by `uniffield fuse model.checkpoint=...` (field.uff)
negatives: [object, things, stuff, texture, wall, floor, ceiling]  # a negative equal to the query is left out
temperature: 10.0     # softmax temperature tau
weighting: none       # none | spatial (confidence 1 / (1 + normalised TSDF uncertainty)) | product (also / (1 + feature's))
discount: evidence    # what the confidence scales: evidence (the relevancy above chance, 0.5) | relevancy (all of it)
normalisation: quantile  # quantile | minmax (of the uncertainties, to [0, 1])
quantiles: [0.05, 0.95]  # clip points of the quantile normalisation
surface: auto         # auto (fused if the field has fused teacher features, else mesh) | fused (the fusion's
                      # voxel centres) | mesh (its vertices) | zero_crossing (where the TSDF changes sign)
min_component: 20     # mesh pieces of fewer triangles are left out (specks around single voxels)
top_k: 3              # clusters reported
relative: 0.8         # cluster candidates: score >= relative x the best score ...
min_score: 0.0        # ... and >= min_score
eps: null             # DBSCAN radius, metres (null: two voxels)
min_points: 3         # DBSCAN core size
camera: null          # cameras.json[:index] for the 2D relevancy maps; null: one automatic view per cluster
width: 320            # automatic views' size (given cameras keep theirs)
height: 240
fast: true            # surface-guided rendering of the maps
device: cpu
threads: auto         # torch CPU threads: auto (the cores other processes leave free, re-checked as
                      # frames stream; uniffield/threads.py), a number, or null (torch's default)
out: runs/query/${now:%Y-%m-%d_%H-%M-%S}
progress: true

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  job:
    name: query
    chdir: false
