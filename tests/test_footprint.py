"""`imloc bench footprint` on the synthetic room: the JSON keys per precision (no timed assertions), and the
start-up changes that must not change anything else (lazy CLI imports, shared arena, cached optimised graphs)."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest


def test_footprint_json_keys_on_a_tiny_map(room, tmp_path):
    from imloc.tools.cli import main

    listing, map_path, models = room
    out = tmp_path / "footprint.json"
    rc = main(["bench", "footprint", str(listing), "--format", "list", "--map", str(map_path), "--models", str(models),
               "--threads", "1", "2", "--limit", "2", "--no-cli", "--large-size", "1280", "960", "--json", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())
    entry = report["precisions"]["fp32"]
    assert {"peak_rss_bytes", "first_pose_s", "query_s", "model_bytes"} <= set(entry)
    assert set(entry["query_s"]) == {"1", "2"} and all(v > 0 for v in entry["query_s"].values())
    assert entry["model_bytes"] == sum(f["bytes"] for f in entry["model_files"].values()) > 0
    assert entry["peak_rss_bytes"] > 50e6  # python + numpy + onnxruntime alone exceed this
    cold = entry["per_threads"]["2"]["cold_start"]
    assert set(cold) == {"interpreter_s", "import_s", "map_open_s", "sessions_s", "first_query_s"}
    assert entry["first_pose_s"] > cold["import_s"] + cold["first_query_s"]
    assert entry["per_threads"]["2"]["map_bytes_per_query"]["first"] > 0  # its map images' RGB and depth
    assert entry["accuracy"]["num_queries"] == 2 and entry["same_poses_across_threads"]
    # a device that ships its map's features: the first query extracts no map image
    assert entry["first_pose_prepared_s"] == entry["prepared"]["first_pose_s"] > 0
    assert entry["prepared"]["first_query_extractions"] == 1  # the query alone
    assert entry["per_threads"]["2"]["first_query_extractions"] > 1  # the query and its retrieved map images
    large = report["large_query"]
    assert large["size"] == [1280, 960] and large["large"]["status"] == large["small"]["status"]
    # decoded reduced (a 1/4 JPEG scale) to the map's 320 px working size, never at its full 1280x960
    assert large["large"]["decoded_size"] == [320, 240] == large["small"]["decoded_size"]
    assert large["query_ratio"] > 0 and large["large"]["cli_peak_rss_bytes"] > 50e6


def test_footprint_missing_precision_fails_in_one_line(room, capsys):
    from imloc.tools.cli import main

    listing, map_path, models = room
    rc = main(["bench", "footprint", str(listing), "--format", "list", "--map", str(map_path), "--models", str(models),
               "--precision", "int8", "--threads", "1", "--limit", "1", "--no-cli"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and re.search(r"imloc export xfeat\S* --int8", err[-1])


def test_localize_imports_only_its_subcommand():
    code = ("import sys; from imloc.tools.cli import build_parser; build_parser('localize'); "
            "import json; print(json.dumps(sorted(m for m in sys.modules if m.startswith('imloc.tools.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded = json.loads(out)
    assert "imloc.tools.cmd_localize" in loaded
    others = ("imloc.tools.bench_", "imloc.tools.baselines", "imloc.tools.cmd_demo", "imloc.tools.cmd_export")
    assert not any(m.startswith(others) for m in loaded)


def test_help_still_lists_every_command(capsys):
    from imloc.tools.cli import COMMAND_MODULES, main

    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in COMMAND_MODULES)


def test_optimised_graph_cache_gives_the_same_outputs(models_dir, tmp_path, monkeypatch):
    from imloc.runtime.sessions import create_session, optimized_graph_cache

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    graph = models_dir / "xfeat.onnx"
    cache = optimized_graph_cache(graph, None)
    assert cache is not None and str(cache).startswith(str(tmp_path)) and not cache.exists()
    x = np.random.default_rng(0).random((1, 3, 96, 128), dtype=np.float32)
    first = create_session(graph, 1).run(None, {"image": x})  # optimises and writes the cache
    assert cache.is_file()
    again = create_session(graph, 1).run(None, {"image": x})  # loads the cached optimised graph
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    cache.write_bytes(b"not a graph")  # a broken entry falls back to optimising the original
    assert all(np.array_equal(a, b) for a, b in zip(first, create_session(graph, 1).run(None, {"image": x})))
    monkeypatch.setenv("IMLOC_ORT_CACHE", "0")
    assert optimized_graph_cache(graph, None) is None
    assert optimized_graph_cache(graph, ["CUDAExecutionProvider", "CPUExecutionProvider"]) is None
