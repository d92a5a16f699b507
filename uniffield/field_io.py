"""Deprecated alias of :mod:`uniffield.field.fileformat` (kept for one release).

``import uniffield.field_io`` gives the very module object of :mod:`uniffield.field.fileformat`,
so its functions and its module-level settings (``field_io._CHUNK = ...`` patches the real one)
are those of the field file format.
"""

import sys

from uniffield.field import fileformat as _impl

sys.modules[__name__] = _impl
