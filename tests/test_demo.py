"""`imloc demo` end to end at a reduced size: export, pack, retrieval, localization and evaluation on the
synthetic room, with accuracy bounds against its exact ground truth."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.tools import cmd_demo
from imloc.tools.cli import main

pytest.importorskip("torch")  # the demo exports its models

SMALL = ["--keypoints", "512"]  # 320x240 images need no more; LighterGlue's cost grows with K^2


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One reduced run: 48 frames (12 mapping, 12 query) at 320x240, 4 queries per map, 512 keypoints."""
    work = tmp_path_factory.mktemp("demo")
    args = ["demo", "--workdir", str(work), "--frames", "48", "--queries", "4", "--size", "320x240", *SMALL]
    rc = main(args)
    assert rc == 0
    return work, json.loads((work / "summary.json").read_text())


def test_demo_is_accurate_on_exact_ground_truth(demo):
    _, summary = demo
    micro = summary["maps"]["micro"]
    assert micro["num_images"] == 12 and micro["num_queries"] == 4
    # Exact depth and poses: a working pipeline is far below the 7-Scenes threshold.
    assert micro["num_missing"] == 0, micro["statuses"]
    assert micro["median_trans_m"] < 0.02 and micro["median_rot_deg"] < 0.5, micro
    assert micro["recall_at_threshold"] == 1.0
    assert max(micro["trans_m"]) < 0.05
    assert 0 < micro["median_time_s"] < 60


def test_demo_nano_is_smaller_and_localizes_near_its_images(demo):
    _, summary = demo
    micro, nano = summary["maps"]["micro"], summary["maps"]["nano"]
    assert nano["num_images"] == 2  # every 8th mapping frame: frame-0000 and frame-0032
    assert nano["map_kb"] < micro["map_kb"] / 3
    # The first query (frame-0002) is next to nano's first image; it must localize just as well.
    assert nano["trans_m"][0] < 0.05 and nano["rot_deg"][0] < 1.0, nano


def test_demo_writes_plots_and_table(demo, capsys):
    work, summary = demo
    for key in ("error_cdf", "matches"):
        image = cv2.imread(summary["plots"][key])
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 300
        assert image.std() > 10  # something was drawn
    matches = cv2.imread(str(work / "matches.png"))
    assert matches.shape[1] == 2 * 320  # query and map image side by side at the query's height


def test_demo_second_run_reuses_the_cache(demo, capsys):
    work, first = demo
    stamp = (work / "scene" / "synthetic.json").stat().st_mtime_ns
    maps = {p: (work / "maps" / f"{p}.imloc").stat().st_mtime_ns for p in ("micro", "nano")}
    rc = main(["demo", "--workdir", str(work), "--frames", "48", "--queries", "1", "--size", "320x240", *SMALL])
    assert rc == 0
    out = capsys.readouterr().out
    assert "exporting" not in out  # models were already there
    assert (work / "scene" / "synthetic.json").stat().st_mtime_ns == stamp
    assert {p: (work / "maps" / f"{p}.imloc").stat().st_mtime_ns for p in ("micro", "nano")} == maps
    assert "micro" in out and "nano" in out and "median dt" in out
    # the shipped defaults, named in the table, and the failed queries shown beside it
    from imloc.runtime.localizer import default_conf

    assert first["matcher"] == default_conf["matcher"] == "xfeat+mnn"
    assert f"matcher {default_conf['matcher']}, top-{default_conf['retrieval']['topk']}" in out
    assert "localized" in out and all("failed" in r for r in first["maps"].values())
    second = json.loads((work / "summary.json").read_text())
    for r in second["maps"].values():
        for name, status in r["failed"].items():
            assert f"{name} ({status})" in out


def test_demo_default_workdir_is_the_user_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cmd_demo.default_workdir() == tmp_path / "imloc" / "demo"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cmd_demo.default_workdir() == Path.home() / ".cache" / "imloc" / "demo"


def test_bad_options_exit_2(tmp_path, capsys):
    assert main(["demo", "--workdir", str(tmp_path), "--size", "640"]) == 2
    assert "--size" in capsys.readouterr().err
    assert main(["demo", "--workdir", str(tmp_path), "--frames", "3"]) == 2
    assert main(["demo", "--workdir", str(tmp_path), "--keypoints", "8"]) == 2
    if "CUDAExecutionProvider" not in __import__("onnxruntime").get_available_providers():
        assert main(["demo", "--workdir", str(tmp_path / "w"), "--device", "cuda"]) == 2
        assert "CUDAExecutionProvider" in capsys.readouterr().err
        assert not (tmp_path / "w").exists()  # refused before any work
    (tmp_path / "models").mkdir()
    with pytest.raises(InputError, match="lacks"):
        cmd_demo.ensure_models(tmp_path / "models", "xfeat+lighterglue", explicit=True)
    with pytest.raises(InputError, match="unknown matcher"):
        cmd_demo.missing_models(tmp_path / "models", "sift+magic")


def test_matches_drawing_marks_inliers(tmp_path):
    from imloc.tools.demo_plots import draw_matches

    q = np.zeros((60, 80, 3), np.uint8)
    r = np.zeros((30, 40, 3), np.uint8)
    path = draw_matches(q, r, np.array([[10.0, 10.0], [50.0, 40.0]]), np.array([[5.0, 5.0], [20.0, 20.0]]),
                        np.array([True, False]), tmp_path / "m.png")
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert img.shape == (60, 160, 3)
    assert img[10, 10, 1] > 150 and img[10, 10, 0] < 100  # inlier end point: green
    assert img[40, 50, 0] > 150 and img[40, 50, 1] < 100  # outlier: red
