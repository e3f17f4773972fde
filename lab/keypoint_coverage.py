"""Probe: `mapping.upsample`'s keypoint coverage of every map image of a dataset, measured as map building measures it
(RESULTS "Small objects matched larger"): the first matcher's keypoints at each preset's working side, the share of
a 16 x 16 grid's cells holding one, and how many images fall under the rule's threshold.

usage: python lab/keypoint_coverage.py MODELS DATASET FORMAT [SPLIT]
"""

import sys

import numpy as np
from imloc.maps.depth.config import merge
from imloc.maps.depth.estimator import DepthEstimator, keypoint_coverage
from imloc.maps.depth.pipeline import mapping_conf
from imloc.maps.presets import preset
from imloc.maps.readers import read_dataset
from imloc.tools.cmd_pack import undistorted

models, path, fmt = sys.argv[1:4]
dataset = read_dataset(path, fmt, sys.argv[4] if len(sys.argv) > 4 else None)
for name in ("full", "micro"):
    settings = preset(name)
    conf = merge(mapping_conf({}, settings.rgb_size))
    frames = [f.at_size(conf["max_image_side"]) for f in undistorted(dataset.mapping)]
    matcher = DepthEstimator(frames, models, conf, settings.depth_size).matcher
    rule = conf["upsample"]
    cov = np.array([keypoint_coverage(matcher.extract_query(f.load_image()), rule["grid"]) for f in frames])
    print(f"{name}: {len(cov)} images, coverage {cov.min():.3f}-{cov.max():.3f} (median {np.median(cov):.3f}), "
          f"{int((cov < rule['below_coverage']).sum())} under {rule['below_coverage']}", flush=True)
