"""Fused map depth (imloc.maps.depth.fusion): triangulated where estimated, sensor elsewhere."""

from pathlib import Path

import numpy as np
import pytest
from imloc.core.errors import DatasetError, InputError
from imloc.core.geometry import Camera
from imloc.maps.depth.fusion import fuse_depth, fused_frames
from imloc.maps.readers.base import Frame
from imloc.tools.cli import main

CAMERA = Camera("PINHOLE", 8, 6, (10.0, 10.0, 3.5, 2.5))


def _depths():
    """A sensor plane at 2.1 m with a hole, an estimate at 2.0 m on the left half with its own holes."""
    sensor = np.full((6, 8), 2.1, np.float32)
    sensor[0, :] = 0  # sensor hole (top row)
    estimated = np.zeros((6, 8), np.float32)
    estimated[:, :4] = 2.0
    estimated[3, 1] = np.nan  # not valid either
    estimated[4, 2] = -1.0
    return estimated, sensor


def test_fuse_prefers_estimate_and_fills_from_sensor():
    estimated, sensor = _depths()
    fused = fuse_depth(estimated, sensor)
    assert fused.dtype == np.float32 and fused.shape == (6, 8)
    assert np.all(fused[:, :4][np.isfinite(estimated[:, :4]) & (estimated[:, :4] > 0)] == 2.0)
    assert fused[3, 1] == pytest.approx(2.1) and fused[4, 2] == pytest.approx(2.1)  # invalid estimate: sensor
    assert np.all(fused[1:, 4:] == pytest.approx(2.1))  # no estimate: sensor
    assert np.all(fused[0, 4:] == 0)  # neither: invalid
    assert np.all(fused[0, :4] == 2.0)  # the estimate fills the sensor's hole
    assert np.all(np.isfinite(fused))


def test_fuse_without_sensor_and_shape_mismatch():
    estimated, _ = _depths()
    alone = fuse_depth(estimated, None)
    assert np.all(alone[:, 4:] == 0) and alone[3, 1] == 0 and alone[0, 0] == 2.0
    with pytest.raises(InputError, match="differ in size"):
        fuse_depth(estimated, np.ones((5, 8), np.float32))
    with pytest.raises(InputError, match="HxW"):
        fuse_depth(np.ones(4, np.float32), None)


def _frame(name, depth=None):
    return Frame(name, Path(f"{name}.png"), CAMERA, np.eye(3), np.zeros(3),
                 None if depth is None else (lambda: depth))


def test_fused_frames_pair_by_name():
    estimated, sensor = _depths()
    sensor_frames = [_frame("b", sensor), _frame("a", sensor * 2), _frame("c")]
    est_frames = [_frame("a", estimated), _frame("b", estimated), _frame("c", estimated)]
    out = fused_frames(sensor_frames, est_frames)
    assert [f.name for f in out] == ["b", "a", "c"]
    assert out[0].load_depth()[1, 6] == pytest.approx(2.1) and out[1].load_depth()[1, 6] == pytest.approx(4.2)
    assert out[0].load_depth()[1, 0] == 2.0
    assert np.all(out[2].load_depth()[:, 4:] == 0)  # no sensor depth: the estimate alone
    assert sensor_frames[0].load_depth()[1, 0] == pytest.approx(2.1)  # the inputs are not modified
    with pytest.raises(DatasetError, match="b has no estimated depth"):
        fused_frames(sensor_frames, est_frames[:1])
    bad = fused_frames([_frame("a", np.ones((5, 8), np.float32))], [_frame("a", estimated)])
    with pytest.raises(DatasetError, match="differ in size"):
        bad[0].load_depth()


@pytest.mark.parametrize("depth", ["triangulate", "fused"])
def test_pack_estimated_depth_needs_models(seven_scenes, tmp_path, capsys, depth):
    rc = main(["pack", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--preset", "micro",
               "--depth", depth, "--out", str(tmp_path / "m.imloc"), "--quiet"])
    assert rc == 2
    assert "needs a models folder" in capsys.readouterr().err
    assert not (tmp_path / "m.imloc").exists()


def test_bench_accuracy_fused_methods_and_cache_reuse(tmp_path):
    from imloc.tools.bench_accuracy import DEPTH_SUFFIXES, parse_methods, reuse_depth_work

    plan = parse_methods(["full_fused", "micro_fused", "full"], ["xfeat+mnn"])
    assert plan == [("full_fused", "xfeat+mnn"), ("micro_fused", "xfeat+mnn"), ("full", "xfeat+mnn")]
    assert DEPTH_SUFFIXES["fused"] == "fused" and DEPTH_SUFFIXES["tri"] == "triangulate"
    tri, fused = tmp_path / "s-full-triangulate.imloc", tmp_path / "s-full-fused.imloc"
    (tmp_path / "s-full-triangulate.imloc.depth-work" / "key").mkdir(parents=True)
    (tmp_path / "s-full-triangulate.imloc.depth-work" / "key" / "a.npz").write_bytes(b"x")
    reuse_depth_work(tri, fused)
    assert (tmp_path / "s-full-fused.imloc.depth-work" / "key" / "a.npz").read_bytes() == b"x"
    (tmp_path / "s-full-triangulate.imloc.depth-work" / "key" / "b.npz").write_bytes(b"y")
    reuse_depth_work(tri, fused)  # an existing cache is left alone
    assert not (tmp_path / "s-full-fused.imloc.depth-work" / "key" / "b.npz").exists()
    reuse_depth_work(tmp_path / "none.imloc", tmp_path / "other.imloc")  # nothing to reuse: no-op
    assert not (tmp_path / "other.imloc.depth-work").exists()


def test_bench_accuracy_min_cossim_checks(seven_scenes, tmp_path, capsys):
    import argparse

    from imloc.tools.bench_accuracy import matching_options

    assert matching_options(argparse.Namespace(max_keypoints=None, min_cossim=None)) == {}
    # one fixed threshold for every method: the product's per-pair strict threshold is switched off
    assert matching_options(argparse.Namespace(max_keypoints=1024, min_cossim=0.9)) == {
        "max_keypoints": 1024, "min_cossim": 0.9, "strict_cossim": None}
    base = ["bench", "accuracy", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--work", str(tmp_path)]
    assert main([*base, "--min-cossim", "1.5"]) == 2
    assert "--min-cossim must be in [-1, 1]" in capsys.readouterr().err
    assert main([*base, "--min-cossim", "0.9", "--matchers", "xfeat+lighterglue"]) == 2
    assert "mutual-nearest-neighbour" in capsys.readouterr().err


@pytest.mark.slow
def test_pack_fused_on_7scenes(seven_scenes, models_dir, tmp_path):
    """`imloc pack --depth fused` on real data: the stored depth is the triangulated one where that exists
    and covers at least what either source covers alone (nano s50: 3 map images, all 20 as covisible views)."""
    from imloc.runtime.mapfile.reader import open_map

    work = tmp_path / "tri.imloc.depth-work"
    maps = {}
    for depth in ("sensor", "triangulate", "fused"):
        out = tmp_path / f"{'tri' if depth == 'triangulate' else depth}.imloc"
        if depth == "fused":
            import shutil

            shutil.copytree(work, tmp_path / "fused.imloc.depth-work")  # same estimate, not recomputed
        rc = main(["pack", str(seven_scenes), "--format", "7scenes", "--split", "s50", "--preset", "nano",
                   "--depth", depth, "--models", str(models_dir), "--retrieval", "none", "--out", str(out),
                   "--quiet", "--workers", "1", *(["--keep-cache"] if depth != "sensor" else [])])
        assert rc == 0
        maps[depth] = out
    with open_map(maps["sensor"]) as s, open_map(maps["triangulate"]) as t, open_map(maps["fused"]) as f:
        assert f.meta["created"]["depth"] == "fused" and f.num_images == 3
        for i in range(f.num_images):
            ds, dt, df = s.depth(i), t.depth(i), f.depth(i)
            assert (df > 0).mean() >= max((ds > 0).mean(), (dt > 0).mean()) - 0.02
            both = (dt > 0) & (df > 0)
            assert both.mean() > 0.1
            # each map quantizes over its own image's depth range (format v2), so the same depth comes back within
            # half a code step of each map: at most exp((step_a + step_b) / 2) - 1 apart
            def requantized(a, b, i=i):
                steps = [np.log(m.images[i].depth_range[1] / m.images[i].depth_range[0]) / 254 for m in (a, b)]
                return np.exp(sum(steps) / 2) - 1
            # the estimate, not the sensor, where it exists (the two disagree by 3-5 % here)
            assert np.median(np.abs(df[both] / dt[both] - 1)) <= requantized(t, f)
            sensor_too = both & (ds > 0)
            to_sensor = np.median(np.abs(df[sensor_too] / ds[sensor_too] - 1))
            assert np.median(np.abs(df[both] / dt[both] - 1)) < 0.5 * to_sensor
            only_sensor = (dt == 0) & (ds > 0) & (df > 0)
            assert np.median(np.abs(df[only_sensor] / ds[only_sensor] - 1)) <= requantized(s, f)


def test_bench_ablation_variants_and_errors(seven_scenes, tmp_path, capsys):
    from imloc.tools.bench_ablation import parse_variants

    assert parse_variants(["a={}", 'b={"depth": "fused", "ransac": {"max_reproj_error": 6}}']) == [
        ("a", {}), ("b", {"depth": "fused", "ransac": {"max_reproj_error": 6}})]
    for bad, message in (["x"], "NAME=JSON"), (["x={"], "not JSON"), (["x=[1]"], "must be an object"), \
            (['x={"depth": "lidar"}'], "depth must be one of"), (["x={}", "x={}"], "unique"):
        with pytest.raises(InputError, match=message):
            parse_variants(bad)
    rc = main(["bench", "ablation", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--variants", "a={}",
               "--work", str(tmp_path)])
    assert rc == 2
    assert "run `imloc bench accuracy ... --methods full` first" in capsys.readouterr().err
