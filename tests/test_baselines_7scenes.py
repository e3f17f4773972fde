"""`imloc bench accuracy` on a handful of real 7-Scenes queries: the baselines against the product's micro
map, same retrieval and matcher. A mini split (the first 6 s25 map frames, the 5 queries between them)
keeps it fast; keypoints are capped at 2048 for the same reason."""

import json

import numpy as np
import pytest
from imloc.tools.cli import main


@pytest.fixture(scope="module")
def report(mini_scene, models_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-accuracy")
    argv = ["bench", "accuracy", str(mini_scene), "--format", "7scenes", "--split", "mini",
            "--methods", "top1", "interp", "hloc", "micro", "--max-keypoints", "2048", "--work", str(out / "work"),
            "--models", str(models_dir), "--json", str(out / "acc.json"), "--plot", str(out / "cdf.png"), "--quiet"]
    assert main(argv) == 0
    data = json.loads((out / "acc.json").read_text())
    return data, out


def test_report_fields_and_plot(report):
    data, out = report
    assert data["dataset"] and data["split"] == "mini" and data["num_queries"] == 5
    names = [m["name"] for m in data["methods"]]
    assert names == ["top1", "interp/xfeat+mnn", "hloc/xfeat+mnn", "micro/xfeat+mnn"]
    for m in data["methods"]:
        assert set(m) >= {"name", "median_trans_m", "median_rot_deg", "recall", "map_bytes", "query_s"}
        assert list(m["recall"]) == ["5cm_5deg"] and m["map_bytes"] > 0 and m["query_s"] > 0
    png = out / "cdf.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_baselines_are_ordered_as_expected(report):
    rows = {m["name"].split("/")[0]: m for m in report[0]["methods"]}
    hloc, micro, top1, interp = rows["hloc"], rows["micro"], rows["top1"], rows["interp"]
    errors = np.array([np.inf if e is None else e for e in hloc["per_query"]["trans_m"]])
    assert (errors < 0.10).sum() >= 4  # the structure-based baseline localises most queries
    assert hloc["points"] > 1000 and hloc["mean_reproj_px"] < 4.0
    # the top retrieved pose is only a coarse guess: the product is far better
    assert top1["median_trans_m"] > 2 * micro["median_trans_m"]
    assert top1["median_rot_deg"] > 2 * micro["median_rot_deg"]
    # the essential matrices give a much better rotation than the top image
    assert interp["median_rot_deg"] < top1["median_rot_deg"]
    # sizes: keypoints + descriptors of every map image dwarf a micro map
    assert hloc["map_bytes"] > 10 * micro["map_bytes"] > 10 * top1["map_bytes"]


def test_bad_method_is_one_clear_error(mini_scene, capsys, tmp_path):
    argv = ["bench", "accuracy", str(mini_scene), "--format", "7scenes", "--split", "mini", "--methods", "bogus",
            "--work", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "unknown method(s) bogus" in err and "Traceback" not in err
