"""`imloc pack` and `imloc info` end to end (real 7-Scenes frames) and their one-line errors."""

import json

import pytest
from imloc.runtime.mapfile.reader import open_map
from imloc.tools.cli import main


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc, err, *words):
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0]


@pytest.fixture(scope="module")
def s50_nano(seven_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "nano.imloc"
    rc = main(["pack", str(seven_scenes), "--format", "7scenes", "--split", "s50", "--preset", "nano",
               "--out", str(out), "--workers", "1", "--quiet"])  # fmt: skip
    assert rc == 0
    return out


def test_pack_and_info(s50_nano, capsys):
    rc, out, _ = run_cli(capsys, "info", s50_nano, "--json", "--verify")
    assert rc == 0
    info = json.loads(out)
    assert info["num_images"] == 3  # 20 map frames of s50, every 8th by name
    assert info["preset"] == "nano" and info["verified"]
    b = info["bytes"]
    assert b["rgb"] + b["depth"] + b["descriptors"] + b["metadata"] == b["total"] == s50_nano.stat().st_size
    assert info["resolutions"]["rgb"] == [{"size": [420, 315], "count": 3}]  # nano = micro: RGB 420 px
    assert info["resolutions"]["depth"] == [{"size": [70, 52], "count": 3}]
    with open_map(s50_nano) as m:
        assert m.names == sorted(m.names)
        assert (m.depth(0) > 0).mean() > 0.5  # registered sensor depth survived
    rc, out, _ = run_cli(capsys, "info", s50_nano)
    assert rc == 0 and "3 images" in out


def test_pack_is_deterministic_across_workers(seven_scenes, s50_nano, tmp_path, capsys):
    out = tmp_path / "again.imloc"
    rc, stdout, _ = run_cli(capsys, "pack", seven_scenes, "--format", "7scenes", "--split", "s50", "--preset", "nano",
                            "--out", out, "--workers", "2", "--quiet")  # fmt: skip
    assert rc == 0 and "3 images" in stdout
    assert out.read_bytes() == s50_nano.read_bytes()


def test_info_errors(tmp_path, capsys):
    rc, _, err = run_cli(capsys, "info", tmp_path / "missing.imloc")
    assert_one_line_error(rc, err, "no such map")
    bad = tmp_path / "bad.imloc"
    bad.write_bytes(b"IMLOCMAP" + b"\0" * 200)
    rc, _, err = run_cli(capsys, "info", bad)
    assert_one_line_error(rc, err, "checksum")


def test_pack_errors(seven_scenes, tmp_path, capsys):
    out = tmp_path / "m.imloc"
    out.write_bytes(b"IMLOCMAP previous map")  # a map by its magic: pack may replace it (anything else needs --force)
    base = ["pack", seven_scenes, "--split", "s50", "--out", out, "--quiet"]
    cases = [
        (["--format", "nosuch", "--preset", "micro"], "unknown dataset format"),
        (["--format", "7scenes", "--preset", "tiny"], "unknown preset"),
        (["--format", "7scenes", "--budget", "2XB"], "cannot read size"),
        (["--format", "7scenes", "--budget", "1KB"], "cannot fit"),
        (["--format", "7scenes", "--preset", "micro", "--depth", "lidar"], "unknown depth source"),
        (["--format", "7scenes", "--preset", "micro", "--retrieval", "megaloc"], "needs --models"),
        (["--format", "7scenes", "--preset", "micro", "--depth-bits", "12"], "--depth-bits"),
        (["--format", "7scenes", "--budget", "2MB", "--depth-range", "fixed"], "needs --preset"),
        (["--format", "7scenes", "--preset", "micro", "--depth-range", "wide"], "depth range"),
        (["--format", "7scenes", "--preset", "micro", "--covisible-depths", "1", "4"], "--covisible-depths"),
    ]
    for extra, words in cases:
        rc, _, err = run_cli(capsys, *base, *extra)
        assert_one_line_error(rc, err, words)
    rc, _, err = run_cli(capsys, "pack", tmp_path / "nowhere", "--format", "7scenes", "--preset", "micro", "--out", out)
    assert_one_line_error(rc, err, "does not exist")
    rc, _, err = run_cli(capsys, "pack", seven_scenes, "--format", "7scenes", "--preset", "micro", "--out", tmp_path)
    assert_one_line_error(rc, err, "is a folder")
    assert out.read_bytes() == b"IMLOCMAP previous map"  # nothing replaced the old file
