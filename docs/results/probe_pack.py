"""Pack a variant map from a base map's cached matches: other mapping options and/or other storage settings.

argv: DATA PRESET OUT CACHE JSON [FORMAT [SPLIT]]; CACHE is the base map's `.depth-work` folder. JSON: mapping
options (`{"triangulation": {...}}`, as `imloc.maps.depth.triangulated_frames(conf=...)` takes them), plus an
optional "settings" object of `imloc.maps.presets.MapSettings` fields that replace the preset's
(`{"settings": {"depth_size": 280}}`).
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

data, name, out, cache, conf = sys.argv[1], sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4]), json.loads(sys.argv[5])
fmt = sys.argv[6] if len(sys.argv) > 6 else "list"
split = sys.argv[7] if len(sys.argv) > 7 else None
settings = replace(preset(name), **conf.pop("settings", {}))
frames = mapping.triangulated_frames(load_map_frames(data, fmt, split), models_dir=MODELS, progress=False,
                                     depth_size=settings.depth_size, stride=settings.stride, cache_dir=cache,
                                     conf=conf or None)
meta = {"preset": name, "created": {"by": "probe", "source": {"path": data, "format": fmt, "split": split},
                                    "depth": "triangulate", "probe": conf, "settings": settings.to_dict()}}
result = builder.pack(frames, out, settings, meta=meta, progress=False,
                      finalize=lambda staging: describe_map(staging, MODELS, progress=False))
print("wrote", out, result.num_bytes)
