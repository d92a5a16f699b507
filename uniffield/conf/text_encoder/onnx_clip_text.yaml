# CLIP's text tower exported to ONNX by contrib/export_maskclip_onnx.py, with the tokenizer it
# wrote beside it (uniffield.text.onnx_clip): queries in the space of teacher=maskclip_onnx.
name: onnx_clip_text
path: null             # the text .onnx file (maskclip_text.onnx); required at run time
tokenizer: null        # tokenizer.json; null: the one named in the model's metadata (<model>.json)
prompt: "a photo of a {}."   # template, {} = the query
threads: null
space: null            # null: the export's metadata
