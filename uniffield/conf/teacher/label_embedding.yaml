# The synthetic teacher: each pixel's class-name text embedding, area-pooled to patch resolution
# and L2-normalised, like MaskCLIP's dense features (uniffield.teachers.label_embedding).
# Needs labelled frames (dataset=synthetic); class names come from the scene at run time.
name: label_embedding
text_encoder: minilm   # a registered text encoder (minilm: real semantics; hashing: tests)
class_names: null      # null: the scene's class names, set at run time
patch: 16              # patch edge in pixels; features are (dim, ceil(H/patch), ceil(W/patch))
smoothing: bilinear    # upsampling back to pixels: bilinear or nearest
unlabeled: zero        # unlabeled pixels: zero (count as zero vectors) or exclude (from the mean)
normalize: true        # L2-normalise each patch vector (empty patches stay zero)
