# Any ONNX image model mapping a (1, 3, H, W) float image to (1, C, h, w) dense features
# (uniffield.teachers.onnx_teacher); maskclip_onnx and dino_onnx are presets of it.
name: onnx
path: null             # the .onnx file (required at run time)
input_size: null       # [H, W]; null: the model's fixed size, or the image rounded to `multiple`
multiple: 1
mean: [0.0, 0.0, 0.0]  # normalisation the model expects, RGB in [0, 1]
std: [1.0, 1.0, 1.0]
output: null
dim: null              # null: read it from the model
threads: null
tile: false
tile_overlap: 0.25
space: null            # the features' embedding space; null: the export's metadata, else "onnx"
