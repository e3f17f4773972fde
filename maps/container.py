"""Old home of the map format, kept only for runtime/localizer.py, which the lead is rewriting (issue 24): delete
this file once it imports `imloc.runtime.mapfile.reader.open_map` and `imloc.runtime.mapfile.format.depth_source`.
The format is `imloc.runtime.mapfile` (format, reader, codecs); the writer is `imloc.maps.writer`."""

from imloc.runtime.mapfile.format import depth_source  # noqa: F401
from imloc.runtime.mapfile.reader import open_map  # noqa: F401
