"""Old home of EXIF reading, kept only for runtime/images.py, which the lead is rewriting (issue 24): delete this
file once it imports `imloc.runtime.exif`."""

from imloc.runtime.exif import apply_orientation, camera_from_exif, exif_orientation  # noqa: F401
