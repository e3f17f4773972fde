"""`imloc bench depth` and `imloc bench build`: argument errors are one-line ImlocErrors; `bench build`'s JSON
on 3 frames (the full runs are measured, not tested here)."""

import pytest
from imloc.tools.cli import main


def test_bench_depth_missing_data(tmp_path, capsys):
    assert main(["bench", "depth", "--data", str(tmp_path / "nothing"), "--work", str(tmp_path)]) == 2
    assert "7-Scenes data not found" in capsys.readouterr().err


def test_bench_depth_unknown_preset(seven_scenes, tmp_path, capsys):
    assert main(["bench", "depth", "--data", str(seven_scenes), "--preset", "huge", "--work", str(tmp_path)]) == 2
    assert "unknown preset" in capsys.readouterr().err




def test_bench_build_json(seven_scenes, models_dir, tmp_path):
    """`imloc bench build` on 3 frames, local engine: one run with the JSON fields the projection is made from."""
    import json

    out = tmp_path / "build.json"
    assert main(["bench", "build", "--data", str(seven_scenes), "--frames", "3", "--workers", "1", "--models",
                 str(models_dir), "--work", str(tmp_path / "w"), "--quiet", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["identical_maps"] and report["images"] == 3
    (run,) = report["runs"]
    assert (run["engine"], run["workers"], run["images"], run["task_overhead_s"]) == ("local", 1, 3, None)
    assert run["s_per_image"] > 0 and run["images_per_hour"] == 3600 / run["s_per_image"]
    stages = run["stages_s_per_image"]
    assert stages["depth_wall"] > 0 and stages["encode_pack_wall"] > 0
    assert stages["depth_wall"] + stages["encode_pack_wall"] == pytest.approx(run["s_per_image"])
    assert 0 <= run["mean_covisible"] <= 2  # among the other two frames
    assert run["bytes_per_image"]["cache_files"] > 0 and run["bytes_per_image"]["results_to_driver"] == 0


def test_bench_build_errors(seven_scenes, tmp_path, capsys):
    assert main(["bench", "build", "--data", str(tmp_path / "nothing"), "--work", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["bench", "build", "--data", str(seven_scenes), "--workers", "0", "--work", str(tmp_path)]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
