"""`imloc bench scale` at toy size: the JSON has the fields the issue asks for, with figures that add up."""

import json

from imloc.tools.cli import main


def test_bench_scale_small(tmp_path):
    out = tmp_path / "scale.json"
    rc = main(["bench", "scale", "--images", "400", "--open-sizes", "200", "--queries", "3", "--backends", "faiss",
               "--covis-sizes", "60", "--tile-size", "40", "--workdir", str(tmp_path / "w"), "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["num_images"] == 400 and set(r["open"]) == {"200", "400"}
    assert r["open_s"] > 0 and r["open_rss_bytes"] >= 0 and r["file_bytes"] > 400 * 640 * 2
    assert set(r["retrieval_top10_s"]) == {"exact", "index"}
    if r["index_recall_at_10"] is not None:
        assert 0 <= r["index_recall_at_10"] <= 1
    t = r["tiles"]
    assert t["tiles"] >= 2 and 0 < t["prior_50m"]["bytes_opened"] < t["total_bytes"]
    cov = r["covisibility"][0]
    assert cov["poses"] == 60 and 0 <= cov["identical_lists_fraction"] <= 1
