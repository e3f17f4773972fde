"""Pack a preset's map with some storage settings changed, reusing the base map's cached matches.

argv: DATA FORMAT SPLIT PRESET OUT CACHE SETTINGS_JSON  (SPLIT "-" for none; CACHE the base map's `.depth-work`;
SETTINGS_JSON e.g. '{"depth_size": 280}', fields of `imloc.maps.presets.MapSettings`).
"""

import json
import sys
from dataclasses import replace
from pathlib import Path

from imloc.maps import builder
from imloc.maps import depth as mapping
from imloc.maps.describe import describe_map
from imloc.maps.presets import preset
from imloc.tools.cmd_pack import load_map_frames

MODELS = "out/ba/models"

data, fmt, split, name, out, cache = sys.argv[1:7]
split = None if split == "-" else split
settings = replace(preset(name), **json.loads(sys.argv[7]))
frames = mapping.triangulated_frames(load_map_frames(data, fmt, split), models_dir=MODELS, progress=False,
                                     depth_size=settings.depth_size, stride=settings.stride, cache_dir=cache)
meta = {"preset": name, "created": {"by": "probe", "source": {"path": data, "format": fmt, "split": split},
                                    "depth": "triangulate", "settings": settings.to_dict()}}
result = builder.pack(frames, Path(out), settings, meta=meta, progress=False,
                      finalize=lambda staging: describe_map(staging, MODELS, progress=False))
print("wrote", out, result.num_bytes)
