"""`imloc pack --mapping JSON`: map-building options, checked before any work and recorded in the map."""

import json

import pytest
from imloc.tools.cli import main


@pytest.mark.parametrize("text, depth, message", [
    ('{"matcher": "xfeat+mnn"}', "sensor", "--mapping applies to --depth triangulate or fused"),
    ("{matcher", "triangulate", "--mapping: not JSON"),
    ('["xfeat+mnn"]', "triangulate", "--mapping must be a JSON object"),
    ('{"covisibility": {"max_covisbile": 3}}', "triangulate", "mapping.covisibility.max_covisbile"),
    ('{"min_confidence": "high"}', "triangulate", "option mapping.min_confidence must be float"),
])
def test_bad_mapping_options_fail_in_one_line(room, tmp_path, capsys, text, depth, message):
    listing, _, models = room
    out = tmp_path / "m.imloc"
    rc = main(["pack", str(listing), "--format", "list", "--preset", "micro", "--depth", depth, "--models",
               str(models), "--mapping", text, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_mapping_options_reach_the_build_and_the_map(room, tmp_path):
    from imloc.maps.depth.cache import load_result
    from imloc.runtime.mapfile.reader import open_map

    listing, _, models = room
    out, cache = tmp_path / "m.imloc", tmp_path / "work"
    options = {"covisibility": {"max_covisible": 2}}
    assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--depth", "triangulate",
                 "--models", str(models), "--mapping", json.dumps(options), "--cache", str(cache), "--out",
                 str(out), "--quiet"]) == 0
    with open_map(out) as reader:
        assert reader.meta["created"]["mapping"]["options"] == options
    results = [f for f in cache.rglob("*.npz") if "probe" not in f.parts and not f.parent.name.startswith("matches-")]
    stats = [load_result(f)["stats"] for f in results]
    assert stats and max(s["covisible"] for s in stats) == 2  # the build used them
