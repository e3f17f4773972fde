"""mapping.upsample: an image whose keypoints cover little of it is matched larger, the choice cached and named."""

import json

import numpy as np
from imloc.maps.depth import estimator
from imloc.tools.cli import main


def test_keypoint_coverage_counts_the_cells_holding_a_valid_keypoint():
    xy = np.array([[1, 1], [2, 3], [30, 1], [30, 30], [17, 17]], np.float32)  # cells (0,0) x2, (3,0), (3,3), (2,2)
    feats = {"keypoints_work": xy, "valid": np.array([1, 1, 1, 1, 0], bool), "size": np.array([[32, 32]], np.float32)}
    assert estimator.keypoint_coverage(feats, grid=4) == 3 / 16  # the invalid (padding) keypoint counts for nothing
    assert estimator.keypoint_coverage({**feats, "valid": np.zeros(5, bool)}, grid=4) == 0.0
    assert estimator.keypoint_coverage({"keypoints": xy}) == 1.0  # no keypoint budget of its own: never upsampled


ON_AT_MICRO = {"upsample": {"min_depth_size": 70}}  # the rule, on at micro's 70 px depth (off there by default)


def test_the_rule_applies_to_maps_with_fine_depth_only():
    from imloc.maps.depth.config import merge, upsample_rule

    conf = merge({})
    assert upsample_rule(conf, 560) == conf["upsample"] and upsample_rule(conf, 280) is None
    assert upsample_rule(merge(ON_AT_MICRO), 70) is not None
    assert upsample_rule(merge({"upsample": {"below_coverage": 0}}), 560) is None


def _pack(listing, models, out, cache, mapping=ON_AT_MICRO):
    extra = ["--mapping", json.dumps(mapping)] if mapping else []
    assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--depth", "triangulate", "--models",
                 str(models), "--cache", str(cache), "--out", str(out), "--quiet", *extra]) == 0
    from imloc.runtime.mapfile.reader import open_map

    with open_map(out) as reader:
        return reader.meta["created"]["mapping"]["upsampled_images"], list(reader.names)


def _depths(cache):
    from imloc.maps.depth.cache import load_result

    files = sorted(f for f in cache.glob("*/*.npz") if not f.parent.name.startswith("matches-"))
    return {f.name.split(".")[0]: load_result(f) for f in files}


def test_images_with_little_coverage_are_matched_larger(room, tmp_path, monkeypatch):
    listing, _, models = room
    cache = tmp_path / "work"
    monkeypatch.setattr(estimator, "keypoint_coverage", lambda feats, grid=16: 0.0)  # every image: a small object
    upsampled, names = _pack(listing, models, tmp_path / "a.imloc", cache)
    assert upsampled == sorted(names)  # the map names them
    results = _depths(cache)
    assert all(r["stats"]["upsampled"] for r in results.values())
    flags = [bool(z["upsampled"]) for z in map(np.load, cache.glob("matches-*/*.npz")) if "upsampled" in z.files]
    assert flags and all(flags)  # the first matcher's matches say so (the fallback's never upsample)
    # the choice is stored with the matches: a rebuild from the cache names the same images whatever it measures now
    monkeypatch.setattr(estimator, "keypoint_coverage", lambda feats, grid=16: 1.0)
    (tmp_path / "a.imloc").unlink()
    for f in cache.glob("[!m]*/*.npz"):  # drop the results, keep the matches
        f.unlink()
    assert _pack(listing, models, tmp_path / "a.imloc", cache)[0] == upsampled
    # off: the same images matched at their working side, so other keypoints and other depth
    plain_cache = tmp_path / "plain"
    monkeypatch.setattr(estimator, "keypoint_coverage", lambda feats, grid=16: 0.0)
    assert _pack(listing, models, tmp_path / "b.imloc", plain_cache, None)[0] == []  # micro: off by default
    plain = _depths(plain_cache)
    assert not any(r["stats"]["upsampled"] for r in plain.values())
    assert any(len(plain[k]["keypoints"]) != len(results[k]["keypoints"]) or
               not np.array_equal(plain[k]["keypoints"], results[k]["keypoints"]) for k in plain)
