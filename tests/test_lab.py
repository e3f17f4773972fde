"""Every lab script (lab/, unshipped) runs once on tiny inputs, so what reproduces a RESULTS figure keeps working."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "lab"


def run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(LAB / script), *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=300)


def _report(preset: str, rows: list[tuple[str, int, float]]) -> dict:
    return {"preset": preset, "num_queries": 4, "variants": [
        {"name": n, "map": f"out/{n}.imloc", "map_bytes": b, "median_trans_m": m, "median_rot_deg": 0.1,
         "recall": 1.0, "paired_median_dtrans_m": 0.0, "queries_better": 2} for n, b, m in rows]}


def test_every_lab_script_is_tested():
    tested = {"storage_plot.py", "ablation_rows.py", "liftable_probe.py", "correspondence_probe.py",
              "depth_reference.py", "keypoint_coverage.py"}
    assert {p.name for p in LAB.glob("*.py")} == tested
    assert not list((ROOT / "docs").rglob("*.py")) and not list((ROOT / "docs").rglob("*.sh"))  # none left in docs


def test_storage_plot(tmp_path):
    runs = [{"median_trans_m": 0.01, "map_bytes": 5_000_000}]
    baseline = {k: {"runs": runs} for k in ("synroom", "templering", "castle", "mic", "7s")}
    (tmp_path / "baseline.json").write_text(json.dumps(baseline))
    (tmp_path / "abl_synroom_full_q.json").write_text(json.dumps(
        _report("full", [("base", 900_000, 0.009), ("q75", 700_000, 0.011)])))
    (tmp_path / "abl_synroom_micro_rgb.json").write_text(json.dumps(_report("micro", [("base", 90_000, 0.012)])))
    out = tmp_path / "plot.png"
    done = run("storage_plot.py", str(tmp_path), str(out))
    assert done.returncode == 0, done.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_storage_plot_names_a_missing_map(tmp_path):
    (tmp_path / "baseline.json").write_text(json.dumps({k: {"runs": [{"median_trans_m": 0.01, "map_bytes": 1}]}
                                                        for k in ("synroom", "templering", "castle", "mic", "7s")}))
    report = _report("full", [("base", 0, 0.01)])
    (tmp_path / "abl_castle_full_x.json").write_text(json.dumps(report))
    done = run("storage_plot.py", str(tmp_path), str(tmp_path / "p.png"))
    assert done.returncode == 1 and "no map_bytes" in done.stderr and "Traceback" not in done.stderr


def test_ablation_rows(tmp_path):
    path = tmp_path / "abl.json"
    path.write_text(json.dumps(_report("full", [("base", 1, 0.0123), ("d280", 1, 0.0150)])))
    done = run("ablation_rows.py", str(path))
    assert done.returncode == 0, done.stderr
    assert "base" in done.stdout and "1.230 cm" in done.stdout and "d280" in done.stdout and "2 better" in done.stdout
    report = json.loads(path.read_text())  # per-query errors: better / worse by more than 5 % and 0.2 mm
    report["variants"][0]["per_query_trans_m"] = [0.010, 0.010, 0.010, 1.0]
    report["variants"][1]["per_query_trans_m"] = [0.005, 0.0102, 0.020, 0.02]
    path.write_text(json.dumps(report))
    done = run("ablation_rows.py", str(path))
    assert done.returncode == 0, done.stderr
    assert "better / worse by 5 %: 2 / 1" in done.stdout


def test_keypoint_coverage(room):
    listing, _, models = room
    done = run("keypoint_coverage.py", str(models), str(listing), "list")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    # the room's textured walls: every image well covered, none under the rule's threshold
    assert [ln.split(":")[0] for ln in lines] == ["full", "micro"] and all(ln.endswith("0 under 0.38") for ln in lines)


def test_liftable_probe(room):
    listing, map_path, models = room
    done = run("liftable_probe.py", str(listing), "list", "", str(map_path), str(models), "1")
    assert done.returncode == 0, done.stderr
    assert "paired" in done.stdout and "CPU s per query" in done.stdout


def test_correspondence_probe(room):
    listing, map_path, models = room
    done = run("correspondence_probe.py", str(listing), "list", "", str(map_path), str(models), "--baseline")
    assert done.returncode == 0, done.stderr
    summary = done.stdout.strip().splitlines()[-1]
    # the tiny room's test models give the baseline no points: only the product's side must carry numbers
    assert re.match(r"median: ours corr \d+, <8px \d+, residual [0-9.]+ px; hloc-style corr \d+", summary), summary
    assert re.search(r"pose error cm: ours [0-9.]+, pycolmap 4 px [0-9.]+, 12 px [0-9.]+$", summary), summary


def test_depth_reference(room, tmp_path):
    listing, map_path, models = room
    out = tmp_path / "swap.imloc"
    # the map against itself: no difference; then a map whose depth is the reference's where it has its own
    done = run("depth_reference.py", str(listing), str(map_path), str(map_path), "accuracy", str(out), str(models))
    assert done.returncode == 0, done.stderr
    assert "relative difference median 0.00 %" in done.stdout.splitlines()[-2] and out.is_file()
    from imloc.runtime.mapfile.reader import open_map

    with open_map(map_path) as a, open_map(out) as b:
        assert b.names == a.names
        for i in range(a.num_images):
            np.testing.assert_allclose(b.depth(i), a.depth(i), rtol=0.02)
    bad = run("depth_reference.py", str(listing), str(map_path), str(map_path), "other", str(out), str(models))
    assert bad.returncode == 1 and "MODE must be" in bad.stderr and "Traceback" not in bad.stderr
    before = map_path.read_bytes()
    onto = run("depth_reference.py", str(listing), str(map_path), str(out), "reference", str(map_path), str(models))
    assert onto.returncode == 1 and "is one of the input maps" in onto.stderr and map_path.read_bytes() == before
