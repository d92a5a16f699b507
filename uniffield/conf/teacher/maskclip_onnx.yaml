# MaskCLIP dense features from a user's ONNX file (uniffield.teachers.onnx_teacher). No weights
# can be downloaded here: export the model with the scripts in contrib/ and set teacher.path.
name: maskclip_onnx
path: null             # the .onnx file (required at run time)
input_size: null       # [H, W] the image is resized to; null: the model's, or the image's
multiple: 16           # with dynamic input axes, the image size is rounded to a multiple of this
mean: [0.48145466, 0.4578275, 0.40821073]   # CLIP normalisation, RGB in [0, 1]
std: [0.26862954, 0.26130258, 0.27577711]
output: null           # model output with the features; null: the first
dim: 512               # feature size (ViT-B/16 CLIP); null: read it from the model
threads: null          # onnxruntime intra-op threads; null: its default
