"""`imloc bench depth --synthetic` end to end on a tiny synthetic room (6 map images of 320x240, 18 deg apart)
with the real XFeat graph (models_dir): JSON fields, sane errors against the exact depth, the 8-bit code's
quantization error and its clipping below 0.25 m, the plot. Plus the metric helpers on hand-made arrays."""

import json

import numpy as np
import pytest
from imloc.maps import codecs
from imloc.tools.cli import main
from imloc.tools.depth_quality import DepthQuality, band_edges, keypoint_cells, sample_reference, summarize


@pytest.fixture(scope="module")
def bench(models_dir, tmp_path_factory):
    work = tmp_path_factory.mktemp("bench-depth")
    argv = ["bench", "depth", "--synthetic", "--scales", "1,0.1", "--synthetic-images", "6", "--synthetic-loop", "20",
            "--synthetic-size", "320x240", "--work", str(work), "--models", str(models_dir), "--workers", "1",
            "--json", str(work / "depth.json"), "--plot", str(work / "depth.png"), "--quiet"]
    assert main(argv) == 0
    return json.loads((work / "depth.json").read_text()), work


def test_bench_depth_synthetic_fields_and_errors(bench):
    out, work = bench
    assert (work / "depth.png").stat().st_size > 10_000
    assert [d["dataset"] for d in out["datasets"]] == ["synthetic-room@1", "synthetic-room@0.1"]
    one, tenth = out["datasets"]
    assert one["images"] == 6 and one["scale"] == 1 and one["reference"] == "exact (rendered)"
    assert len(one["bands"]) == 6 and one["bands"][0]["lo_m"] == 0 and one["bands"][-1]["hi_m"] is None
    # The scaled room is the same room: depths scale exactly.
    assert tenth["median_depth_m"] == pytest.approx(0.1 * one["median_depth_m"], rel=1e-5)
    assert set(one["grids"]) == {"full", "micro"}
    assert one["grids"]["full"]["grid_size"] == [320, 240] and one["grids"]["micro"]["grid_size"] == [70, 52]
    kp = one["keypoints"]
    assert kp["observed"] > 1000 and 0.1 < kp["triangulated_share"] <= 1
    # Exact poses and depth: keypoints within a few percent (measured 3.0 % at this size and spacing).
    assert kp["error"]["median"] < 0.05 and kp["error"]["under_5pct"] > 0.5
    assert sum(b["observed"] for b in kp["bands"]) == kp["observed"]
    for grid in one["grids"].values():
        assert 0.1 < grid["completeness"] <= 1
        parts = grid["completeness_keypoint_cells"] + grid["completeness_fill_cells"]
        assert grid["completeness"] == pytest.approx(parts)
        assert grid["fill_cells"]["median"] < 0.05 and grid["estimate"]["n"] > 1000
        assert grid["estimate"]["p90"] >= grid["estimate"]["median"]
        # 8 bits over 0.25-128 m: at most 1.24 % for depths inside the range (the room at scale 1 is).
        assert grid["quantization"]["p90"] <= 0.0125 and grid["quantization"]["n"] == grid["reference_cells"]
        assert grid["stored"]["median"] < grid["estimate"]["median"] + 0.0125
        assert sum(b["reference_cells"] for b in grid["bands"]) == grid["reference_cells"]
        for key in ("n", "median", "p90", "bias", "under_1pct", "under_2pct", "under_5pct"):
            assert key in grid["estimate"]
    # At scale 0.1 the room is 0.1-0.45 m deep. Each image's codes span its own range, so nothing clips and the
    # quantization error is the scale-1 one; the room's cameras look out at the walls (their axes never converge),
    # so map building finds the covisibility range by a probe triangulation, which scales with the room.
    assert tenth["grids"]["full"]["quantization"]["median"] == pytest.approx(
        one["grids"]["full"]["quantization"]["median"], rel=0.02)
    check, check1 = tenth["covisibility_check"], one["covisibility_check"]
    np.testing.assert_allclose(check["used"]["depth_range_m"], np.multiply(0.1, check1["used"]["depth_range_m"]),
                               rtol=0.05)
    assert check["used"]["views_per_image"] == pytest.approx(check1["used"]["views_per_image"])
    assert check["used"]["views_per_image"] >= 0.8 * check["scene"]["views_per_image"]


def test_bench_depth_list_without_depth_is_one_line_error(tmp_path, capsys):
    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "list.txt").write_text("mapping a a.png PINHOLE 64 48 50 50 31.5 23.5 1 0 0 0 0 0 0\n")
    assert main(["bench", "depth", "--data", str(tmp_path / "list.txt"), "--format", "list", "--work",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "without depth" in err and len(err.strip().splitlines()) == 1


def test_bench_depth_bad_scales(tmp_path, capsys):
    assert main(["bench", "depth", "--synthetic", "--scales", "1,-2", "--work", str(tmp_path)]) == 2
    assert "--scales" in capsys.readouterr().err


def test_quality_helpers():
    s = summarize(np.array([0.0, 0.015, -0.03, 0.1]))
    assert s["n"] == 4 and s["under_1pct"] == 0.25 and s["under_2pct"] == 0.5 and s["under_5pct"] == 0.75
    assert summarize(np.zeros(0))["median"] is None
    np.testing.assert_allclose(band_edges(2.0, (0.5, 2.0)), [0, 1, 4, np.inf])
    ref = np.tile(np.arange(10, 18, dtype=np.float32), (6, 1))  # depth = x + 10, a slanted plane
    ref[0, 0] = 0
    np.testing.assert_allclose(sample_reference(ref, np.array([[2.25, 3.5], [0.6, 0.2], [-3.0, 1.0]])),
                               [12.25, 11.0, 0.0])  # bilinear; nearest next to an invalid pixel; outside: 0
    cells = keypoint_cells(np.array([[0.0, 0.0], [7.0, 5.0], [3.0, 3.0]]), np.array([1.0, 1.0, 0.0]), 8, 6, 4, 3)
    assert cells[0, 0] and cells[2, 3] and cells.sum() == 2
    # Grid parts: a perfect estimate on half the cells.
    q = DepthQuality(band_edges(4.5, (1.0,)))
    full = np.full((6, 8), 4.5, np.float32)
    est = codecs.resize_depth(full, 4, 3)
    est[:, 2:] = 0
    q.add_grid("g", est, full, np.array([[0.0, 0.0]]), np.array([4.5]))
    g = q.report()["grids"]["g"]
    assert g["completeness"] == 0.5 and g["estimate"]["median"] == 0 and g["completeness_keypoint_cells"] == 1 / 12
    assert g["quantization"]["median"] == 0  # a flat depth is its own range's endpoint: stored exactly
