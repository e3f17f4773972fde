"""`imloc bench ablation` end to end on the synthetic room: variants are paired query by query over seeds."""

import json
import shutil

import pytest
from imloc.maps.readers import read_dataset
from imloc.tools.cli import main


def test_ablation_pairs_a_copy_of_the_base_map_exactly(room, tmp_path):
    listing, micro, models = room
    work = tmp_path / "work"
    (work / "maps").mkdir(parents=True)
    shutil.copy(micro, work / "maps" / f"{read_dataset(listing, 'list').name}-all-micro-sensor.imloc")
    variant = tmp_path / "variant.imloc"
    shutil.copy(micro, variant)
    out = tmp_path / "ablation.json"
    rc = main(["bench", "ablation", str(listing), "--format", "list", "--preset", "micro", "--seeds", "2",
               "--work", str(work), "--models", str(models), "--json", str(out), "--variants", "base={}",
               f'copy={{"map": "{variant}"}}', 'loose={"ransac": {"max_reproj_error": 30.0}}',
               'top1={"retrieval": {"topk": 1}}'])
    assert rc == 0
    report = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    rows = {r["name"]: r for r in report["variants"]}
    assert report["num_queries"] == len(rows["base"]["per_query_trans_m"]) == 8
    # The same map under the same seeds gives the same per-query errors: nothing better, a zero paired difference.
    assert rows["copy"]["per_query_trans_m"] == rows["base"]["per_query_trans_m"]
    assert rows["copy"]["paired_median_dtrans_m"] == 0.0 and rows["copy"]["queries_better"] == 0
    # A variant map reports the depth it holds and its bytes.
    assert rows["copy"]["depth"] == "sensor" and rows["copy"]["map_bytes"] == variant.stat().st_size
    assert rows["loose"]["config"] == {"ransac": {"max_reproj_error": 30.0}}
    assert rows["loose"]["per_query_trans_m"] != rows["base"]["per_query_trans_m"]
    assert "paired_median_dtrans_m" not in rows["base"]
    # Retrieval options pick other map images: that variant is matched anew (its own cache entry), not lifted
    # from the base's top-5 matches.
    assert rows["top1"]["per_query_trans_m"] != rows["base"]["per_query_trans_m"]
    assert all(0 <= r["false_accepts"] <= 8 for r in rows.values())
