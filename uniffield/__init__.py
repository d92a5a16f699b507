"""UniFField: generalizable, uncertainty-aware neural feature fields from posed RGB-D frames.

Heavy libraries (torch, open3d, onnxruntime) are imported by the modules that need them, so that
``import uniffield`` and ``uniffield --help`` stay fast.
"""

__version__ = "0.1.0"

#: The plugin API version this release implements. A plugin declares the version it targets.
PLUGIN_API_VERSION = 1
