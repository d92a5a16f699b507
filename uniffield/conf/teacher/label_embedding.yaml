# The synthetic teacher: each pixel's class-name text embedding, area-pooled to patch resolution
# and L2-normalised, like MaskCLIP's dense features (uniffield.teachers.label_embedding).
# Needs labelled frames (dataset=synthetic); class names come from the scene at run time.
name: label_embedding
text_encoder: minilm   # a registered text encoder (minilm: real semantics; hashing: tests)
class_names: null      # null: the scene's class names, set at run time
patch: 16              # patch edge in pixels; features are (dim, ceil(H/patch), ceil(W/patch))
reference_width: null  # null: patch in the frame's pixels; W: in pixels of a W-wide frame, scaled
                       # to the frame's width (640: MaskCLIP ViT-B/16's 40x30 grid of a 640x480
                       # Kinect frame, so patch 4 on 160x120; the shipped checkpoint trained on null)
smoothing: bilinear    # upsampling back to pixels: bilinear or nearest
unlabeled: zero        # unlabeled pixels: zero (count as zero vectors) or exclude (from the mean)
normalize: true        # L2-normalise each patch vector (empty patches stay zero)
