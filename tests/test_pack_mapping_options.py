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
    ('{"completion": {"min_views": 0}}', "triangulate", "mapping.completion needs"),
    ('{"completion": {"views": 3}}', "triangulate", "mapping.completion.views"),
    ('{"upsample": {"below_coverage": 1.5}}', "triangulate", "mapping.upsample.below_coverage must be in [0, 1]"),
    ('{"upsample": {"factor": 8}}', "triangulate", "mapping.upsample.factor must be in [1, 4]"),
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
        assert reader.meta["created"]["mapping"]["fallback_matcher"] == "disk+lightglue"
    results = [f for f in cache.rglob("*.npz") if "probe" not in f.parts and not f.parent.name.startswith("matches-")]
    stats = [load_result(f)["stats"] for f in results]
    assert stats and max(s["covisible"] for s in stats) == 2  # the build used them
    # the map names the images the fallback matcher ran on, as their per-image stats say
    with open_map(out) as reader:
        chosen = reader.meta["created"]["mapping"]["fallback_images"]
        assert len(chosen) == sum(s["fallback"] for s in stats) and set(chosen) <= set(reader.names)
        # and those whose fill took the few-view edge (2 covisible views each here)
        wide = reader.meta["created"]["mapping"]["wide_fill_images"]
        assert len(wide) == sum(s["wide_fill"] for s in stats) and set(wide) <= set(reader.names)
        # and those whose depth was completed from their covisible views (under 1500 keypoints of their own)
        completed = reader.meta["created"]["mapping"]["completed_images"]
        assert len(completed) == sum(s["triangulated"] < 1500 for s in stats) and set(completed) <= set(reader.names)
        # and those matched larger (the room's textured walls: none)
        assert reader.meta["created"]["mapping"]["upsampled_images"] == [] and not any(s["upsampled"] for s in stats)
    assert sum(s["wide_fill"] for s in stats) == sum(s["covisible"] <= 3 and s["triangulated"] >= 300 for s in stats)


def test_a_models_folder_without_the_fallback_matcher_builds_without_it(room, tmp_path):
    import shutil

    from imloc.runtime.manifest import read_manifest, update_manifest
    from imloc.runtime.mapfile.reader import open_map

    listing, _, models = room
    full = read_manifest(models)["models"]
    subset = tmp_path / "models"  # what queries need only: no disk, no lightglue
    subset.mkdir()
    for name in ("xfeat", "xfeat_gem_pyr"):
        shutil.copy(models / full[name]["file"], subset / full[name]["file"])
    update_manifest(subset, {n: full[n] for n in ("xfeat", "xfeat_gem_pyr")})
    out = tmp_path / "m.imloc"
    with pytest.warns(UserWarning, match="lacks disk, lightglue: images with few triangulated keypoints keep"):
        assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--depth", "triangulate",
                     "--models", str(subset), "--out", str(out), "--quiet"]) == 0
    with open_map(out) as reader:
        assert reader.meta["created"]["mapping"]["fallback_matcher"] is None
