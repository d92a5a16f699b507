# MaskCLIP dense features from an ONNX file (uniffield.teachers.onnx_teacher). No weights can be
# downloaded here: export the model with contrib/export_maskclip_onnx.py (on a machine with
# internet access; contrib/README.md) and set teacher.path. Text queries then use the text tower
# exported beside it (text_encoder=onnx_clip_text).
name: maskclip_onnx
path: null             # the .onnx file (required at run time)
input_size: null       # [H, W] the image is resized to (the tile size with tile); null: the model's
multiple: 16           # with dynamic input axes, the image size is rounded to a multiple of this
mean: [0.48145466, 0.4578275, 0.40821073]   # CLIP normalisation, RGB in [0, 1]
std: [0.26862954, 0.26130258, 0.27577711]
output: null           # model output with the features; null: the first
dim: 512               # feature size (ViT-B/16 CLIP); null: read it from the model
threads: null          # onnxruntime intra-op threads; null: its default
tile: false            # true: overlapping tiles of the model's input size instead of one resize
tile_overlap: 0.25     # least overlap of neighbouring tiles (fraction of a tile)
space: null            # embedding space; null: the export's metadata (<model>.json), else clip-vit-b16
