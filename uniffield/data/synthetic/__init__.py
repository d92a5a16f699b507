"""The embedded procedural indoor-scene data set (``dataset=synthetic``).

World frame: z up, floor at ``z = 0``, metres; camera poses camera-to-world, OpenCV axes.
Open3D is imported only when frames are rendered.
"""

from uniffield.data.synthetic.layout import CLASS_NAMES, ObjectInfo
from uniffield.data.synthetic.scene import SyntheticScene

__all__ = ["CLASS_NAMES", "ObjectInfo", "SyntheticScene"]
