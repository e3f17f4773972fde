"""imloc.runtime.mapfile: the `*.imloc` map format and what a device needs to read it: `format` (constants,
binary structs, checks), `reader` (MapReader, open_map), `codecs` (JPEG XL decoding, depth codes) and
`tile_index` (a tile set's index). Writing maps is map packing's (`imloc.maps.writer`)."""
