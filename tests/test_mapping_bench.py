"""`imloc bench depth` argument errors are one-line ImlocErrors (the full run is measured, not tested here)."""

from imloc.tools.cli import main


def test_bench_depth_missing_data(tmp_path, capsys):
    assert main(["bench", "depth", "--data", str(tmp_path / "nothing"), "--work", str(tmp_path)]) == 2
    assert "7-Scenes data not found" in capsys.readouterr().err


def test_bench_depth_unknown_preset(seven_scenes, tmp_path, capsys):
    assert main(["bench", "depth", "--data", str(seven_scenes), "--preset", "huge", "--work", str(tmp_path)]) == 2
    assert "unknown preset" in capsys.readouterr().err


