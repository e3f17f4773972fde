"""`imloc bench ransac` on a tiny grid: JSON layout, ratios against PoseLib, target fields."""

import json

import pytest
from imloc.tools.cli import main


def test_bench_ransac_tiny(tmp_path, capsys):
    pytest.importorskip("poselib")
    out = tmp_path / "ransac.json"
    rc = main(["bench", "ransac", "--n", "500", "--outliers", "0.5", "--seeds", "1",
               "--methods", "numpy,poselib,opencv,numpy_ws", "--json", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())
    cases = report["cases"]
    assert {(c["method"], c["weighted"]) for c in cases} == {
        (m, w) for m in ("numpy", "poselib", "opencv") for w in (False, True)
    } | {("numpy_ws", True)}
    for c in cases:
        assert c["n"] == 500 and c["outlier_ratio"] == 0.5 and c["runs"] == 1
        assert c["time_s"] > 0 and c["success_rate"] == 1.0 and c["rot_err_deg"] < 1.0
        assert c["time_vs_poselib"] > 0
    assert [c for c in cases if c["method"] == "poselib"][0]["time_vs_poselib"] == 1.0
    assert "machine" in report and report["machine"]["cpu_count"] >= 1


def test_bench_ransac_bad_arguments(capsys):
    assert main(["bench", "ransac", "--outliers", "1.5"]) == 2
    assert "ratios must be in [0, 1)" in capsys.readouterr().err
    assert main(["bench", "ransac", "--methods", "magic"]) == 2
