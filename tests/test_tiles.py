"""Tiled maps (imloc tile, imloc.maps.tiles, imloc.runtime.tiles): tiles copy the map's records and blobs byte for
byte, a tile set localizes with a prior exactly as the single map does while opening fewer tiles and bytes, the
open tiles stay within their bound, and adding images rewrites only the tile they fall in."""

import json
import os
import shutil

import numpy as np
import pytest
from imloc.core.digest import sha256_file
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import camera_center
from imloc.maps.readers import read_dataset
from imloc.maps.tiles import add_images, ground_axes, read_index, tile_map
from imloc.runtime.localizer import Localizer
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.result import Prior
from imloc.runtime.tiles import TileSet, is_tile_index
from imloc.tools.cli import main


@pytest.fixture(scope="module")
def tiled_room(room, tmp_path_factory):
    _, map_path, _ = room
    out = tmp_path_factory.mktemp("tiles")
    rc = main(["tile", str(map_path), "--size", "0.5m", "--out", str(out)])
    assert rc == 0
    return out / "tiles.json"


def test_tiles_copy_the_map_exactly(room, tiled_room):
    _, map_path, _ = room
    index = read_index(tiled_room)
    assert is_tile_index(tiled_room) and not is_tile_index(map_path)
    assert len(index["tiles"]) >= 2, "the room must span several tiles for the tests to mean anything"
    with open_map(map_path) as src:
        sets = src.descriptor_sets
        src_by_name = {src.name(i): i for i in range(len(src))}
        assert index["num_images"] == len(src) and sum(t["images"] for t in index["tiles"]) == len(src)
        seen = []
        for t in index["tiles"]:
            path = tiled_room.parent / t["file"]
            assert t["bytes"] == path.stat().st_size and t["sha256"] == sha256_file(path)
            with open_map(path) as tile:
                tile.verify(decode=True)
                order = [src_by_name[n] for n in tile.names]
                assert order == sorted(order)  # the source's order
                for j, i in enumerate(order):
                    assert tile.rgb_bytes(j) == src.rgb_bytes(i) and tile.depth_bytes(j) == src.depth_bytes(i)
                    a, b = tile.records[j], src.records[i]
                    for field in ("qvec", "tvec", "camera_params", "depth_min", "depth_max"):
                        assert np.array_equal(a[field], b[field])
                    c = camera_center(tile.image(j).R, tile.image(j).t)[list(index["axes"])]
                    assert np.all(c >= t["bounds"]["min"]) and np.all(c < t["bounds"]["max"])
                for name in sets:
                    assert np.array_equal(tile.descriptor_view(name), src.descriptor_view(name)[order])
                seen += order
        assert sorted(seen) == list(range(len(src)))


def test_ground_axes_are_the_two_of_largest_extent():
    centers = np.array([[0, 0, 0], [10, 0.1, 5], [20, 0.2, -5.0]])
    assert ground_axes(centers) == (0, 2)
    assert ground_axes(centers, "xy") == (0, 1)
    with pytest.raises(InputError):
        ground_axes(centers, (1, 1))


def _same(a, b):
    """Same images retrieved in the same order, the same pose bit for bit. The cosines may differ in the last
    float32 bit: BLAS sums a dot product differently for a matrix of all the map's rows than of a tile's."""
    assert a.status == b.status and [n for n, _ in a.retrieved] == [n for n, _ in b.retrieved]
    assert np.allclose([s for _, s in a.retrieved], [s for _, s in b.retrieved], rtol=0, atol=1e-6)
    assert a.num_inliers == b.num_inliers
    if a.R is not None:
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def _compare(map_path, index_path, models, queries, radius, conf=None):
    single = Localizer(map_path, models, conf)
    tiled = Localizer(index_path, models, {**(conf or {}), "tiles": {"max_open": 2}})
    assert tiled.tiles.opened_tiles == set()  # nothing opened up front
    ntiles, total = len(tiled.tiles.tiles), sum(t["bytes"] for t in tiled.tiles.tiles)
    opened = None
    for q in queries:
        prior = Prior(tuple(camera_center(q.R, q.t)), radius)
        _same(single.localize(q.load_image(), q.camera, prior), tiled.localize(q.load_image(), q.camera, prior))
        assert len(tiled.tiles._open) <= 2
        assert len(tiled.tiles.tiles_near(prior.position, radius)) < ntiles
        opened = opened or (len(tiled.tiles.opened_tiles), tiled.tiles.opened_bytes)  # after the first query
    return single, tiled, opened, (ntiles, total)


def test_tile_set_localizes_with_a_prior_as_the_single_map(room, tiled_room):
    listing, map_path, models = room
    queries = read_dataset(listing, "list").queries[:3]
    single, tiled, opened, total = _compare(map_path, tiled_room, models, queries, 0.4, {"retrieval": {"topk": 3}})
    assert opened[0] < total[0] and opened[1] < total[1]
    # no prior: the whole set's retrieval (every tile's descriptors), still the same localization
    q = queries[0]
    a, b = single.localize(q.load_image(), q.camera), tiled.localize(q.load_image(), q.camera)
    _same(a, b)
    assert len(tiled.tiles.opened_tiles) == total[0]


@pytest.mark.slow
def test_tiled_7scenes_map_localizes_with_a_prior_as_the_single_map(seven_scenes, models_dir, tmp_path):
    """The s25 micro map with triangulated depth, tiled at 0.5 m: every 4th query with a 0.5 m prior localizes as
    against the single map, opening fewer tiles and bytes."""
    from imloc.tools.cli import main

    s25 = tmp_path / "s25-micro-tri.imloc"
    assert main(["pack", str(seven_scenes), "--format", "7scenes", "--split", "s25", "--preset", "micro", "--depth",
                 "triangulate", "--models", str(models_dir), "--out", str(s25), "--quiet"]) == 0
    index = tile_map(s25, tmp_path / "tiles", 0.5)
    queries = read_dataset(seven_scenes, "7scenes", "s25").queries[::4]
    _, _, opened, total = _compare(s25, index, models_dir, queries, 0.5)
    assert opened[0] < total[0] and opened[1] < total[1], (opened, total)


def test_lru_bound_and_lazy_open(tiled_room):
    with TileSet(tiled_room, {"max_open": 1}) as ts:
        assert ts.opened_tiles == set()
        names = [ts.name(i) for i in range(len(ts))]
        assert len(ts._open) == 1 and len(ts.opened_tiles) == len(ts.tiles)
        assert len(set(names)) == len(ts)
        far = ts.tiles_near((1e6, 1e6, 1e6), 1.0)
        assert far == []
    with pytest.raises(InputError, match="max_open"):
        TileSet(tiled_room, {"max_open": 0})


def test_adding_images_rewrites_only_that_tile(room, tiled_room, tmp_path):
    from imloc.maps.writer import EncodedImage

    folder = tmp_path / "set"
    shutil.copytree(tiled_room.parent, folder)
    index_path = folder / "tiles.json"
    index = read_index(index_path)
    target = index["tiles"][0]
    with open_map(folder / target["file"]) as tile:
        im = tile.image(0)
        rgb, depth = tile.rgb_bytes(0), tile.depth_bytes(0)
        desc = {n: tile.descriptors(n)[0] for n in tile.descriptor_sets}
    before = {t["file"]: os.stat(folder / t["file"]) for t in index["tiles"]}
    new = EncodedImage("added/one", im.camera, im.R, im.t, rgb, im.rgb_size, depth, im.depth_size, im.depth_bits,
                       im.depth_range)
    assert add_images(index_path, [new], [desc]) == [target["file"]]
    after = read_index(index_path)
    for t in after["tiles"]:
        st = os.stat(folder / t["file"])
        if t["file"] == target["file"]:
            assert t["images"] == target["images"] + 1 and t["sha256"] == sha256_file(folder / t["file"])
        else:  # untouched: same inode, same modification time
            assert (st.st_ino, st.st_mtime_ns) == (before[t["file"]].st_ino, before[t["file"]].st_mtime_ns)
    assert after["num_images"] == index["num_images"] + 1
    with TileSet(index_path) as ts:
        assert "added/one" in list(ts.names)
    assert not [p for p in os.listdir(folder) if p.startswith(".")]  # no temporary files left


def test_bad_tile_sets_fail_with_one_line(tiled_room, tmp_path, capsys):
    bad = tmp_path / "tiles.json"
    bad.write_text("{not json")
    with pytest.raises(MapFormatError, match="not valid"):
        TileSet(bad)
    index = json.loads(tiled_room.read_text())
    index["tiles"][0]["bytes"] += 1
    folder = tmp_path / "stale"
    shutil.copytree(tiled_room.parent, folder)
    (folder / "tiles.json").write_text(json.dumps(index))
    with TileSet(folder / "tiles.json") as ts, pytest.raises(MapFormatError, match="stale index"):
        ts.tile(0)
    assert main(["tile", str(tiled_room.parent / index["tiles"][0]["file"]), "--size", "0m", "--out",
                 str(tmp_path / "x")]) == 2
    assert "tile size" in capsys.readouterr().err


def test_localize_cli_takes_a_tile_index(room, tiled_room, tmp_path):
    listing, _, models = room
    out = tmp_path / "results.txt"
    assert main(["localize", str(listing), "--format", "list", "--map", str(tiled_room), "--models", str(models),
                 "--limit", "1", "--quiet", "--out", str(out)]) == 0
    assert len(out.read_text().split("\n")[0].split()) == 8  # name qw qx qy qz tx ty tz
