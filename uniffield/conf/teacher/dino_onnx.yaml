# DINOv2 patch features from an ONNX file (uniffield.teachers.onnx_teacher), exported with
# contrib/export_dino_onnx.py. Visual-only: no text encoder shares its space, so language
# queries are by example (a 3D point's feature as the query: uniffield query example=[x,y,z]).
name: dino_onnx
path: null             # the .onnx file (required at run time)
input_size: null       # [H, W] the image is resized to (the tile size with tile); null: the model's
multiple: 14           # patch size of ViT-S/14
mean: [0.485, 0.456, 0.406]   # ImageNet normalisation, RGB in [0, 1]
std: [0.229, 0.224, 0.225]
output: null           # model output with the features; null: the first
dim: 384               # feature size (ViT-S/14); null: read it from the model
threads: null
tile: false
tile_overlap: 0.25
space: null            # null: the export's metadata, else dino-vits14
