# The embedded procedural indoor-scene data set (uniffield.data.synthetic.SyntheticScene).
# World frame: z up, floor at z = 0, metres. Every key below is a constructor argument.
name: synthetic
# Which seed range: train (seeds 0..), val (1000000..) or test (2000000..).
split: test
# Scene index within the split (>= 0); seed = split offset + scene.
scene: 0
# Cache folder; null = $UNIFFIELD_CACHE or ~/.cache/uniffield (frames go to <root>/synthetic/).
root: null
# Number of frames along the scan-like camera loop.
num_frames: 60
# Image width in pixels.
width: 640
# Image height in pixels.
height: 480
# Focal length in pixels; null = 577 * width / 640 (ScanNet's depth camera at 640x480).
fx: null
# Vertical focal length in pixels; null = same as fx.
fy: null
# Depth sensor noise (range-dependent Gaussian, disparity quantisation, missing pixels).
noise: false
# Multiplier of the noise model's Gaussian sigma (used only when noise is true).
noise_scale: 1.0
# Kinect-like sensor model of depth and colour (uniffield.data.synthetic.sensor); null = off.
# kinect: projector shadows, missing depth at edges, on dark / grazing / glossy surfaces and out
# of range (0.5 to 4 m), disparity quantisation; auto exposure, vignetting, blur, colour noise.
# Override parameters with a mapping: dataset.sensor={model:kinect,max_range:4.5}. About 1.4x
# the render time. Not with noise.
sensor: null
# basic (the plain procedural look) or rich: saturated colours, dark materials, multi-scale
# grain and stains, soft shadows and light falloff (about 1.5x the render time).
appearance: basic
# Hits farther than this (metres, along the optical axis) get no depth, label or colour.
depth_max: 10.0
# Keep rendered frames on disk (one compressed .npz per frame), keyed by all parameters.
cache: true
