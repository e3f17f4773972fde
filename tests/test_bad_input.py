"""Bad input, as a new user gives it (issue 22): every case ends with one line on stderr naming the problem and the
documented exit status (README "Command line"), never a traceback, and leaves every input byte for byte as it was.

`CASES` is the table: each case builds its command on copies of the synthetic room (`Env`: the room's dataset, its
micro map, a models folder of links, a few EXIF photos) and names the files that must survive it. The tests run
each case in this process; the kill, lock and pipe cases run real `imloc` processes.

`python tests/test_bad_input.py` runs every case as its own `imloc` process and prints the docs/RESULTS.md table
("Bad input (issue 22)"): case, exit status, first stderr line, whether the named files survived.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
PHOTOS = ("frame-0002", "frame-0006", "frame-0010")  # room queries written as EXIF photos


# ------------------------------------------------------------------------------------------------ the inputs


class Env:
    """Copies of everything a case could damage, under `work`: the room dataset (`data/room.txt`), its map, a models
    folder of links (its own manifest.json), photos, a corrupt and a version-1 copy of the map, text files."""

    def __init__(self, work: Path, listing: Path, map_path: Path, models: Path):
        self.work = work
        self.data = work / "data"
        shutil.copytree(listing.parent, self.data)
        self.listing = self.data / "room.txt"
        os.replace(self.data / listing.name, self.listing)
        self.models = work / "models"
        self.models.mkdir()
        for f in Path(models).iterdir():
            if f.suffix == ".onnx":
                (self.models / f.name).symlink_to(f.resolve())
        shutil.copy(Path(models) / "manifest.json", self.models / "manifest.json")
        self.map = work / "room.imloc"
        shutil.copy(map_path, self.map)
        self.photos = work / "photos"
        self.photos.mkdir()
        self._write_photos()
        self.flip = work / "flip.imloc"  # one flipped byte in the RGB blob of map image 3
        self.flipped_image = _flip_rgb_byte(self.map, self.flip, 3)
        self.v1 = work / "v1.imloc"
        from test_maps_container import write_version_1

        write_version_1(self.map, self.v1)
        self.query_list = work / "queries.txt"  # hloc query list of the photos (their exact intrinsics)
        self.query_list.write_text("".join(f"{n}.jpg PINHOLE 320 240 250 250 160 120\n" for n in PHOTOS))

    def _write_photos(self) -> None:
        from imloc.maps.readers import read_dataset
        from photo_testdata import write_photo

        queries = {q.name: q for q in read_dataset(self.listing, "list").queries}
        for name in PHOTOS:
            q = queries[name]
            write_photo(self.photos / f"{name}.jpg", q.load_image(), q.camera.params[0], orientation=1)

    def photo(self, k: int = 0) -> Path:
        return self.photos / f"{PHOTOS[k]}.jpg"

    def image(self, k: int = 0) -> Path:
        return sorted((self.data / "images").glob("*.png"))[k]

    def localize(self, *paths, out=None) -> list:
        argv = ["localize", "--map", self.map, "--models", self.models, *paths, "--quiet"]
        return argv + (["--out", out] if out is not None else [])

    def pack(self, source=None, *extra) -> list:
        return ["pack", source or self.listing, "--format", "list", "--preset", "micro", "--models", self.models,
                "--quiet", *extra]


def _flip_rgb_byte(src: Path, dst: Path, index: int) -> str:
    from imloc.runtime.mapfile.reader import open_map

    data = bytearray(src.read_bytes())
    with open_map(src) as reader:
        rec = reader.records[index]
        data[int(rec["rgb_offset"]) + int(rec["rgb_nbytes"]) // 2] ^= 0xFF
        name = reader.name(index)
    dst.write_bytes(bytes(data))
    return name


def make_env(work: Path, models: Path) -> Env:
    """An Env from nothing but exported models: the room rendered and packed here (what `python tests/...` uses)."""
    from imloc.tools.cli import main
    from imloc.tools.synthetic import make_synthetic_scene

    listing = make_synthetic_scene(work / "scene", seed=0, num_frames=32, size=(320, 240), progress=False)
    map_path = work / "scene-micro.imloc"
    with contextlib.redirect_stdout(io.StringIO()):  # stdout is the table
        assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--models", str(models),
                     "--out", str(map_path), "--quiet"]) == 0
    return Env(work / "env", listing, map_path, models)


# ------------------------------------------------------------------------------------------------ the cases


@dataclass
class Case:
    name: str
    status: int
    message: str  # in the first stderr line (status 0: in stdout or the checked output, see `check`)
    build: Callable[[Env, Path], tuple[list, list[Path]]]  # (argv, files that must not change)
    check: Callable[[Env, Path, str, str], None] | None = None  # more checks: (env, case folder, stdout, stderr)
    group: str = ""
    fixed: bool = True  # False: already handled before issue 22


CASES: list[Case] = []
_group = ""


def case(name: str, status: int, message: str, check=None, fixed: bool = True):
    def add(build):
        CASES.append(Case(name, status, message, build, check, _group, fixed))
        return build

    return add


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


# -- data loss
_group = "data loss"


@case("localize --out is the map", 2, "is the map")
def _(e, d):
    return e.localize(e.photo(), out=e.map), [e.map]


@case("localize --out is a query photo", 2, "is the query image")
def _(e, d):
    return e.localize(e.photo(0), e.photo(1), out=e.photo(1)), [e.photo(1)]


@case("localize --out is models/manifest.json", 2, "lies inside the models folder")
def _(e, d):
    return e.localize(e.photo(), out=e.models / "manifest.json"), [e.models / "manifest.json"]


@case("localize --out is a link to the map", 2, "is the map")
def _(e, d):
    (d / "link.txt").symlink_to(e.map)
    return e.localize(e.photo(), out=d / "link.txt"), [e.map]


@case("localize --out inside the dataset's image folder", 2, "lies inside the folder of query images")
def _(e, d):
    return e.localize(e.listing, out=e.data / "images" / "poses.txt"), [e.image(0)]


@case("localize --out inside the folder of photos it localizes", 2, "lies inside the folder of query images")
def _(e, d):
    return e.localize(e.photos, out=e.photos / "poses.txt"), list(e.photos.iterdir())


@case("localize a rig list: --out beside the list and its images is fine", 0, "/1 rigs (0 invalid input)")
def _(e, d):
    lines = []
    for k in range(2):
        shutil.copy(e.photo(k), d / f"cam{k}.jpg")
        lines.append(f"rig-1 cam{k}.jpg PINHOLE 320 240 250 250 160 120 1 0 0 0 {0.1 * k} 0 0")
    rigs = _write(d / "rigs.txt", "\n".join(lines) + "\n")
    return [*e.localize(rigs, out=d / "results.txt"), "--rigs"], [rigs, d / "cam0.jpg"]


@case("localize --out an existing file that is not results", 2, "is not a results file")
def _(e, d):
    return e.localize(e.photo(), out=_write(d / "notes.txt", "my notes\n")), [d / "notes.txt"]


@case("localize --status-json an existing non-JSON file", 2, "is not a JSON file")
def _(e, d):
    notes = _write(d / "notes.txt", "my notes\n")
    return [*e.localize(e.photo(), out=d / "q.txt"), "--status-json", notes], [notes]


@case("pack --out is a dataset image", 2, "is the dataset image")
def _(e, d):
    return [*e.pack(), "--out", e.image(0)], [e.image(0)]


@case("pack --out is the input list", 2, "is the dataset file")
def _(e, d):
    return [*e.pack(), "--out", e.listing], [e.listing]


@case("pack --out inside the models folder", 2, "lies inside the models folder")
def _(e, d):
    return [*e.pack(), "--out", e.models / "room.imloc"], [e.models / "manifest.json"]


@case("pack --out an existing file that is not a map", 2, "is not an imloc map; pass --force")
def _(e, d):
    return [*e.pack(), "--out", _write(d / "notes.txt", "my notes\n")], [d / "notes.txt"]


def _forced(e, d, out, err):
    from imloc.runtime.mapfile.reader import open_map

    with open_map(d / "notes.txt") as reader:
        assert reader.num_images == 8


@case("pack --out a non-map file with --force", 0, "wrote", check=_forced)
def _(e, d):
    return [*e.pack(), "--out", _write(d / "notes.txt", "my notes\n"), "--force"], [e.listing]


@case("eval --json is the results file", 2, "is the results file")
def _(e, d):
    results = _write(d / "r.txt", "")
    return ["eval", results, e.listing, "--format", "list", "--json", results], [results]


@case("plot cdf --out is the results file", 2, "is the results file")
def _(e, d):
    results = _write(d / "r.txt", "")
    return ["plot", "cdf", results, "--dataset", e.listing, "--format", "list", "--out", results], [results]


@case("tile --out a folder holding the map", 2, "holds the map")
def _(e, d):
    shutil.copy(e.map, d / "room.imloc")
    return ["tile", d / "room.imloc", "--size", "1m", "--out", d], [d / "room.imloc"]


@case("tile --out a folder of other files", 2, "is not a tile set folder")
def _(e, d):
    _write(d / "mine" / "notes.txt", "keep\n")
    return ["tile", e.map, "--size", "1m", "--out", d / "mine"], [d / "mine" / "notes.txt"]


@case("describe a file that is not a map", 2, "not an imloc map", fixed=False)
def _(e, d):
    notes = _write(d / "notes.imloc", "my notes\n" * 20)
    return ["describe", notes, "--models", e.models], [notes]


@case("demo --workdir a folder of other files", 2, "is not an imloc demo work folder")
def _(e, d):
    _write(d / "mine" / "notes.txt", "keep\n")
    return ["demo", "--workdir", d / "mine", "--models", e.models], [d / "mine" / "notes.txt"]


@case("bench ransac --json an existing non-JSON file", 2, "is not a JSON file")
def _(e, d):
    notes = _write(d / "notes.txt", "my notes\n")
    return ["bench", "ransac", "--json", notes], [notes]


@case("export --out a folder whose manifest.json is not JSON", 2, "manifest.json exists and is not a JSON file")
def _(e, d):
    _write(d / "mine" / "manifest.json", "my notes\n")
    return ["export", "--out", d / "mine"], [d / "mine" / "manifest.json"]


# -- results lost
_group = "results lost"


def _corrupt_costs_one_image(e, d, out, err):
    sidecar = json.loads((d / "q.txt.json").read_text())
    skipped = sidecar["summary"]["skipped_map_images"]
    assert list(skipped) == [e.flipped_image] and skipped[e.flipped_image]["num_queries"] >= 1
    per_query = [q["skipped_map_images"] for q in sidecar["queries"].values()]
    assert sum(bool(s) for s in per_query) == skipped[e.flipped_image]["num_queries"]
    assert len(sidecar["queries"]) == 8 and (d / "q.txt").is_file()  # every query was localized and written
    clean = json.loads((d / "clean.txt.json").read_text())["queries"]
    for name, q in sidecar["queries"].items():  # queries that never retrieved the image: the clean map's answer
        if not q["skipped_map_images"]:
            assert q["status"] == clean[name]["status"] and q["R"] == clean[name]["R"], name


@case("localize on a map with one flipped blob byte", 1, "skipped for", check=_corrupt_costs_one_image)
def _(e, d):
    from imloc.tools.cli import main

    with contextlib.redirect_stdout(io.StringIO()):  # the clean map's answers, to compare with
        assert main([str(a) for a in e.localize(e.listing, out=d / "clean.txt")]) == 0
    return e.localize(e.listing, out=d / "q.txt") + ["--map", e.flip], [e.flip]


@case("info on a map with one flipped blob byte", 1, "fails its checksum")
def _(e, d):
    return ["info", e.flip], [e.flip]


@case("info --verify on a map with one flipped blob byte", 1, "fails to decode or pass its checksum")
def _(e, d):
    return ["info", e.flip, "--verify"], [e.flip]


# -- tracebacks and misleading answers
_group = "tracebacks and misleading answers"


@case("UTF-16 query list", 2, "is UTF-16 text; save it as UTF-8")
def _(e, d):
    ql = _write(d / "q16.txt", e.query_list.read_text().encode("utf-16"))
    return [*e.localize(e.photos), "--queries", ql], [ql]


@case("UTF-8 query list with a byte-order mark", 0, "frame-0002.jpg")
def _(e, d):
    ql = _write(d / "qbom.txt", b"\xef\xbb\xbf" + e.query_list.read_bytes())
    return [*e.localize(e.photos), "--queries", ql], [ql]


@case("Latin-1 query list", 2, "is not UTF-8 text")
def _(e, d):
    ql = _write(d / "q1.txt", e.query_list.read_text().replace("frame-0002", "fr\u00e9me").encode("latin-1"))
    return [*e.localize(e.photos), "--queries", ql], [ql]


@case("UTF-16 list dataset", 2, "is UTF-16 text")
def _(e, d):
    listing = _write(e.data / "room16.txt", e.listing.read_text().encode("utf-16"))
    return [*e.pack(listing), "--out", d / "m.imloc"], [listing]


@case("list dataset with a byte-order mark", 0, "wrote")
def _(e, d):
    listing = _write(e.data / "roombom.txt", b"\xef\xbb\xbf" + e.listing.read_bytes())
    return [*e.pack(listing), "--out", d / "m.imloc"], [listing]


@case("UTF-16 split file (7scenes)", 2, "is UTF-16 text")
def _(e, d):
    root = _seven_scenes_like(e, d)
    _write(root / "splits" / "s" / "queries.txt", "frame-000002\n".encode("utf-16"))
    return ["pack", root, "--format", "7scenes", "--split", "s", "--preset", "micro", "--out", d / "m.imloc",
            "--quiet"], [root / "splits" / "s" / "queries.txt"]


@case("a folder named a.jpg as a query", 1, "is a folder, not an image file")
def _(e, d):
    (d / "a.jpg").mkdir()
    return [*e.localize(d / "a.jpg", e.photo()), "--out", d / "q.txt"], []


def _version_1(e, d, out, err):
    assert json.loads(out)["format_version"] == 1


@case("info --json of a version-1 map", 0, "format_version", check=_version_1)
def _(e, d):
    return ["info", e.v1, "--json"], [e.v1]


@case("localize --limit -1", 2, "--limit must be at least 1")
def _(e, d):
    return [*e.localize(e.photo(0), e.photo(1)), "--limit", "-1"], []


@case("localize --limit 0", 2, "--limit must be at least 1")
def _(e, d):
    return [*e.localize(e.photo(0), e.photo(1)), "--limit", "0"], []


@case("bench retrieval --limit -1", 2, "--limit must be at least 1")
def _(e, d):
    return ["bench", "retrieval", "--limit", "-1"], []


@case("the same image under two names in a pack list", 2, "are the same image file")
def _(e, d):
    lines = e.listing.read_text().splitlines()
    first = next(line for line in lines if line.startswith("mapping"))
    twin = first.replace(first.split()[1], "twin", 1)
    listing = _write(e.data / "twins.txt", "\n".join([*lines, twin]) + "\n")
    return [*e.pack(listing), "--out", d / "m.imloc"], [listing]


@case("the same image through a link in a pack list", 2, "are the same image file")
def _(e, d):
    lines = e.listing.read_text().splitlines()
    first = next(line for line in lines if line.startswith("mapping"))
    (e.data / "images" / "alias.png").symlink_to(e.data / first.split()[2])
    twin = first.replace(first.split()[1], "alias", 1).replace(first.split()[2], "images/alias.png")
    listing = _write(e.data / "alias.txt", "\n".join([*lines, twin]) + "\n")
    return [*e.pack(listing), "--out", d / "m.imloc"], [listing]


# -- friction a user hits first
_group = "friction"


def _wrote_map(e, d, out, err):
    assert (d / "m.imloc").is_file()


@case("pack a folder holding imloc.list, --format auto", 0, "wrote", check=_wrote_map)
def _(e, d):
    shutil.copy(e.listing, e.data / "imloc.list")
    return ["pack", e.data, "--format", "auto", "--preset", "nano", "--out", d / "m.imloc", "--quiet"], []


@case("pack a folder holding imloc.list, --format list", 0, "wrote", check=_wrote_map)
def _(e, d):
    shutil.copy(e.listing, e.data / "imloc.list")
    return ["pack", e.data, "--format", "list", "--preset", "nano", "--out", d / "m.imloc", "--quiet"], []


def _photos_in_order(e, d, out, err):
    names = [line.split()[0] for line in (d / "q.txt").read_text().splitlines()]
    assert names == sorted(names) and len(names) == len(PHOTOS)


@case("localize a plain folder of photos", 0, "localized 3/3", check=_photos_in_order)
def _(e, d):
    return e.localize(e.photos, out=d / "q.txt"), list(e.photos.iterdir())


def _version(e, d, out, err):
    assert out.startswith("imloc ") and out.split()[1]


@case("imloc --version", 0, "imloc", check=_version)
def _(e, d):
    return ["--version"], []


def _cache_removed(e, d, out, err):
    assert "depth cache" in out.splitlines()[-1] and "removed" in out.splitlines()[-1]
    assert not (d / "t.imloc.depth-work").exists()


@case("pack --depth triangulate: the cache is named and removed", 0, "depth cache", check=_cache_removed)
def _(e, d):
    return [*e.pack(), "--depth", "triangulate", "--covisible-depths", "0.5", "8", "--retrieval", "none",
            "--out", d / "t.imloc", "--workers", "1"], []


def _cache_kept(e, d, out, err):
    assert f"depth cache kept in {d / 't.imloc.depth-work'}" in out.splitlines()[-1]
    assert any((d / "t.imloc.depth-work").rglob("*.npz"))


@case("pack --depth triangulate --keep-cache", 0, "depth cache kept", check=_cache_kept)
def _(e, d):
    return [*e.pack(), "--depth", "triangulate", "--covisible-depths", "0.5", "8", "--retrieval", "none",
            "--out", d / "t.imloc", "--workers", "1", "--keep-cache"], []


# -- handled before issue 22 (kept as they were)
_group = "already handled"


@case("localize a missing photo", 1, "query image not found", fixed=False)
def _(e, d):
    return [*e.localize(d / "missing.jpg", e.photo()), "--out", d / "q.txt"], []


@case("localize an empty photo", 1, "empty file", fixed=False)
def _(e, d):
    return [*e.localize(_write(d / "empty.jpg", b""), e.photo()), "--out", d / "q.txt"], []


@case("localize a text file named .jpg", 1, "cannot decode query image", fixed=False)
def _(e, d):
    return [*e.localize(_write(d / "text.jpg", "hello"), e.photo()), "--out", d / "q.txt"], []


@case("localize a photo without EXIF intrinsics", 1, "intrinsics", fixed=False)
def _(e, d):
    import cv2
    import numpy as np

    cv2.imwrite(str(d / "plain.jpg"), np.full((240, 320, 3), 128, np.uint8))
    return [*e.localize(d / "plain.jpg", e.photo()), "--out", d / "q.txt"], []


@case("localize --map a missing file", 2, "no such map file", fixed=False)
def _(e, d):
    return ["localize", "--map", d / "none.imloc", "--models", e.models, e.photo()], []


@case("localize --map a file that is not a map", 2, "not an imloc map", fixed=False)
def _(e, d):
    return ["localize", "--map", _write(d / "x.imloc", "hello" * 40), "--models", e.models, e.photo()], []


@case("localize --map a truncated map", 2, "truncated", fixed=False)
def _(e, d):
    cut = _write(d / "cut.imloc", e.map.read_bytes()[:-100])
    return ["localize", "--map", cut, "--models", e.models, e.photo()], [cut]


@case("localize --models a folder without manifest", 2, "manifest", fixed=False)
def _(e, d):
    (d / "empty").mkdir()
    return ["localize", "--map", e.map, "--models", d / "empty", e.photo()], []


@case("localize --topk 0", 2, "--topk must be at least 1", fixed=False)
def _(e, d):
    return [*e.localize(e.photo()), "--topk", "0"], []


@case("localize --workers 0", 2, "--workers must be at least 1", fixed=False)
def _(e, d):
    return [*e.localize(e.photo()), "--workers", "0"], []


@case("localize --config not JSON", 2, "--config", fixed=False)
def _(e, d):
    return [*e.localize(e.photo()), "--config", "{nope"], []


@case("localize --config with a misspelt key", 2, "config.retrieval.tokp", fixed=False)
def _(e, d):
    return [*e.localize(e.photo()), "--config", '{"retrieval": {"tokp": 3}}'], []


@case("localize a folder that is no dataset and holds no photos", 2, "cannot tell the dataset format",
      fixed=False)
def _(e, d):
    _write(d / "stuff" / "notes.txt", "x")
    return e.localize(d / "stuff"), []


@case("an unknown option", 2, "unrecognized arguments", fixed=False)
def _(e, d):
    return [*e.localize(e.photo()), "--frobnicate"], []


@case("pack --format nosuch", 2, "unknown dataset format", fixed=False)
def _(e, d):
    return ["pack", e.listing, "--format", "nosuch", "--preset", "micro", "--out", d / "m.imloc"], []


@case("pack a dataset that does not exist", 2, "does not exist", fixed=False)
def _(e, d):
    return ["pack", d / "nowhere", "--format", "list", "--preset", "micro", "--out", d / "m.imloc"], []


@case("pack --out a folder", 2, "is a folder", fixed=False)
def _(e, d):
    return [*e.pack(), "--out", d], []


@case("pack a list with a malformed line", 2, "line 2", fixed=False)
def _(e, d):
    lines = e.listing.read_text().splitlines()
    listing = _write(e.data / "bad.txt", "\n".join([lines[0], "mapping x images/none.png PINHOLE 3"]) + "\n")
    return [*e.pack(listing), "--out", d / "m.imloc"], [listing]


@case("eval a results file naming an unknown query", 2, "is not a query of", fixed=False)
def _(e, d):
    results = _write(d / "r.txt", "nosuch 1 0 0 0 0 0 0\n")
    return ["eval", results, e.listing, "--format", "list"], [results]


def _seven_scenes_like(e: Env, d: Path) -> Path:
    """A 7-Scenes-shaped folder (intrinsics, frames/ with one frame) for the split-file case."""
    import numpy as np

    root = d / "7s"
    (root / "frames").mkdir(parents=True)
    shutil.copy(e.image(0), root / "frames" / "frame-000000.color.png")
    np.savetxt(root / "frames" / "frame-000000.pose.txt", np.eye(4))
    for name in ("color-intrinsics.txt", "depth-intrinsics.txt"):
        np.savetxt(root / name, [[250, 0, 160], [0, 250, 120], [0, 0, 1]])
    np.savetxt(root / "depth-to-color.txt", np.eye(4))
    _write(root / "splits" / "s" / "mapping.txt", "frame-000000\n")
    return root


# ------------------------------------------------------------------------------------------------ running a case


def digests(paths: list[Path]) -> dict[Path, str | None]:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None for p in paths}


def run_in_process(argv: list, capsys) -> tuple[int, str, str]:
    from imloc.tools.cli import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse: --version, bad options
        rc = e.code
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def run_process(argv: list, timeout: float = 300) -> tuple[int, str, str]:
    done = subprocess.run([sys.executable, "-m", "imloc.tools.cli", *map(str, argv)], capture_output=True,
                          text=True, timeout=timeout)
    return done.returncode, done.stdout, done.stderr


def check_case(c: Case, env: Env, folder: Path, run) -> tuple[int, str, bool]:
    """Run case `c` with `run(argv) -> (rc, out, err)`; (status, first stderr line or the stdout line naming the
    outcome, inputs intact). Fails (AssertionError) where the case does not hold."""
    folder.mkdir(parents=True, exist_ok=True)
    argv, keep = c.build(env, folder)
    before = digests(keep)
    rc, out, err = run(argv)
    intact = digests(keep) == before
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and "Traceback" not in out, err
    assert rc == c.status, f"{c.name}: exit {rc}, expected {c.status}: {err or out}"
    if c.status == 2:
        assert len(lines) == 1 and c.message in lines[0], f"{c.name}: {err}"
    elif c.status == 1:
        assert lines and all(line.startswith("imloc ") for line in lines), f"{c.name}: {err}"
        assert any(c.message in line for line in lines), f"{c.name}: {err}"
    else:
        assert c.message in out or c.message in err, f"{c.name}: {out} {err}"
    assert intact, f"{c.name}: an input changed"
    if c.check is not None:
        c.check(env, folder, out, err)
    shown = next((line for line in lines if c.message in line), lines[0] if lines else "")
    if c.status == 0:
        shown = next((line for line in (out + err).splitlines() if c.message in line), shown)
    return rc, shown, intact


# ------------------------------------------------------------------------------------------------ the tests


@pytest.fixture(scope="module")
def env(room, tmp_path_factory) -> Env:
    listing, map_path, models = room
    return Env(tmp_path_factory.mktemp("bad-input"), listing, map_path, models)


@pytest.mark.parametrize("c", CASES, ids=[c.name for c in CASES])
def test_case(c, env, tmp_path, capsys):
    check_case(c, env, tmp_path, lambda argv: run_in_process(argv, capsys))


def test_every_issue_row_has_a_case():
    """The rows of issue 22's "What was measured" that one command shows, each a case (kill, lock and pipe rows
    are the tests below)."""
    rows = ["localize --out is the map", "localize --out is a query photo", "localize --out is models/manifest.json",
            "pack --out is a dataset image", "pack --out is the input list",
            "localize on a map with one flipped blob byte", "info on a map with one flipped blob byte",
            "UTF-16 query list", "UTF-8 query list with a byte-order mark", "a folder named a.jpg as a query",
            "info --json of a version-1 map", "localize --limit -1", "the same image under two names in a pack list",
            "pack a folder holding imloc.list, --format auto", "localize a plain folder of photos", "imloc --version",
            "pack --depth triangulate: the cache is named and removed"]
    assert set(rows) <= {c.name for c in CASES}


def broken_pipe(env: Env) -> tuple[int, str]:
    """`imloc info MAP --json` whose reader left before the first write: (status, stderr)."""
    p = subprocess.Popen([sys.executable, "-m", "imloc.tools.cli", "info", str(env.map), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    return p.wait(timeout=60), err


def test_broken_pipe_is_quiet(env):
    """`imloc info MAP | head -1` when head is gone first: status 141 (128 + SIGPIPE, as `cat` gets), no stderr."""
    rc, err = broken_pipe(env)
    assert rc == 141 and err == "", err


def two_runs(env: Env, work: Path) -> tuple[int, str, int, bool]:
    """A second `imloc pack` to the --out a first one is writing (slowly: the container's write hook): (its status,
    its stderr, the first one's status, whether the lock is gone afterwards)."""
    work.mkdir(parents=True, exist_ok=True)
    out, lock = work / "m.imloc", work / ".m.imloc.lock"
    slow = {**os.environ, "IMLOC_MAP_WRITE_HOOK": "sleep:0.5"}
    argv = [sys.executable, "-m", "imloc.tools.cli", *map(str, env.pack(None, "--out", out, "--workers", "1"))]
    first = subprocess.Popen(argv, env=slow, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (lock.is_file() and lock.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.05)
    rc, _, err = run_process(env.pack(None, "--out", out, "--workers", "1"))
    first.communicate(timeout=120)
    return rc, err.replace(f"PID {first.pid}", "PID <first>"), first.returncode, not lock.exists()


def test_two_runs_writing_one_output(env, tmp_path):
    """The second run stops with one line, status 2, naming the first one's PID; the first finishes and unlocks."""
    rc, err, first, released = two_runs(env, tmp_path)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "is being written by another imloc run (PID <first>)" in err
    assert first == 0 and released


# -- killed packs: no process survives, the old map stays, SIGTERM/SIGINT end in one line within 2 s


def descendants(pid: int) -> list[int]:
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            for child in Path(f"/proc/{pid}/task/{task}/children").read_text().split():
                out += [int(child), *descendants(int(child))]
    except OSError:
        pass
    return out


def alive(pids: list[int]) -> list[int]:
    """Those still running (a zombie waiting for a parent that never reaps it is dead)."""
    out = []
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                out.append(pid)
        except (OSError, IndexError):
            pass
    return out


def colmap_room(env: Env, root: Path) -> Path:
    """All 32 frames of the room as a COLMAP text model (long enough a pack to kill): packing it imports pycolmap,
    whose glog handler used to turn SIGTERM into a C++ stack dump."""
    from imloc.core.geometry import rotmat_to_qvec
    from imloc.maps.readers import read_dataset

    room = read_dataset(env.listing, "list")
    frames = sorted(room.mapping + room.queries, key=lambda f: f.name)
    (root / "sparse").mkdir(parents=True)
    (root / "images").mkdir()
    cam = frames[0].camera
    fx, fy, cx, cy = cam.params
    _write(root / "sparse" / "cameras.txt", f"1 PINHOLE {cam.width} {cam.height} {fx} {fy} {cx + 0.5} {cy + 0.5}\n")
    lines = []
    for k, f in enumerate(frames, start=1):
        shutil.copy(f.image_path, root / "images" / f"{f.name}.png")
        q, t = rotmat_to_qvec(f.R), f.t
        lines += [f"{k} {' '.join(f'{v:.12g}' for v in [*q, *t])} 1 {f.name}.png", ""]
    _write(root / "sparse" / "images.txt", "\n".join(lines) + "\n")
    _write(root / "sparse" / "points3D.txt", "")
    _write(root / "queries.txt", "")  # no queries: all frames map
    return root


def kill_pack(env: Env, work: Path, sig: int, engine: str = "local") -> dict:
    """Start `imloc pack --depth triangulate` of the room as a COLMAP model over an existing map, send `sig` (SIGINT:
    to the process group, as Ctrl-C does) once two images' depth is done, and
    report: exit status, seconds to exit, stderr, the descendants seen before the kill that are still alive 3 s
    after it (by PID), and whether the old map is intact."""
    work.mkdir(parents=True, exist_ok=True)
    out = work / "m.imloc"
    shutil.copy(env.map, out)
    before = digests([out])
    source = colmap_room(env, work / "colmap")
    argv = ["pack", source, "--format", "colmap", "--split", "queries.txt", "--preset", "micro", "--depth",
            "triangulate", "--models", env.models, "--out", out, "--workers", "2", "--quiet", "--engine", engine,
            "--covisible-depths", "0.5", "8"]
    # Ctrl-C reaches a foreground command: a test runner started in the background (`.ci/run &`) ignores SIGINT, and
    # its children would inherit that and rightly go on
    p = subprocess.Popen([sys.executable, "-m", "imloc.tools.cli", *map(str, argv)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    cache = work / "m.imloc.depth-work"
    deadline = time.monotonic() + 240
    while p.poll() is None and time.monotonic() < deadline:
        done = [f for f in cache.glob("*/*.npz") if not f.parent.name.startswith(("matches-", "probe"))]
        if len(done) >= 2:
            break
        time.sleep(0.05)
    seen = descendants(p.pid)
    assert p.poll() is None and seen, "the pack ended before it could be killed"
    t0 = time.monotonic()
    if sig == signal.SIGINT:
        os.killpg(p.pid, sig)  # Ctrl-C: the whole process group (its own session here)
    else:
        os.kill(p.pid, sig)
    _, err = p.communicate(timeout=60)
    exit_s = time.monotonic() - t0
    end = time.monotonic() + 3
    while alive(seen) and time.monotonic() < end:
        time.sleep(0.05)
    survivors = alive(seen)
    for pid in survivors:  # never leave them to the rest of the suite
        os.kill(pid, signal.SIGKILL)
    return {"rc": p.returncode, "exit_s": exit_s, "err": err, "seen": seen, "survivors": survivors,
            "intact": digests([out]) == before, "staging": list(work.glob(".m.imloc.staging-*"))}


EXPECTED_EXIT = {signal.SIGKILL: -signal.SIGKILL, signal.SIGTERM: 143, signal.SIGINT: 130}


def check_killed(r: dict, sig: int, max_exit_s: float = 2.0) -> None:
    assert r["survivors"] == [], f"still running after the kill: {r['survivors']} of {r['seen']}"
    assert r["intact"] and not r["staging"]
    assert r["rc"] == EXPECTED_EXIT[sig], r
    lines = r["err"].strip().splitlines()
    assert all(line.startswith("imloc pack: ") for line in lines), r["err"]  # warnings included: no C++ dump
    if sig != signal.SIGKILL:  # the last line says it, in one line
        assert "is unchanged" in lines[-1], r["err"]
        assert lines[-1].startswith("imloc pack: terminated (SIGTERM)" if sig == signal.SIGTERM else
                                    "imloc pack: interrupted")
        assert r["exit_s"] < max_exit_s, r["exit_s"]


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT], ids=["kill-9", "term", "int"])
def test_a_killed_pack_leaves_no_process(env, tmp_path, sig):
    check_killed(kill_pack(env, tmp_path, sig), sig)


@pytest.mark.parametrize("sig", [signal.SIGKILL, pytest.param(signal.SIGTERM, marks=pytest.mark.slow),
                                 pytest.param(signal.SIGINT, marks=pytest.mark.slow)], ids=["kill-9", "term", "int"])
def test_a_killed_ray_pack_leaves_no_process(env, tmp_path, sig):
    pytest.importorskip("ray", reason='ray is not installed (pip install -e ".[cluster]")')
    # Ray's own graceful stop of the local instance it started takes most of the time: measured 1.9-2.1 s
    check_killed(kill_pack(env, tmp_path, sig, engine="ray"), sig, max_exit_s=4.0)


def test_pack_help_documents_split_per_format(capsys):
    from imloc.tools.cli import main

    with pytest.raises(SystemExit):
        main(["pack", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("7scenes: a folder of splits/", "colmap and kapture: a text file of query image names",
                  "cambridge, list"):
        assert words in text, words


def test_first_eta_counts_from_the_first_result():
    """The first image of each worker also opens its models: 5 s, then 1 s per image. Counted from the first result
    the ETA is the real one, not 2.5x it (what the plain bar says after two results)."""
    from imloc.maps.depth.pipeline import _advance
    from tqdm import tqdm

    now = [0.0]
    bar = tqdm(total=10, file=io.StringIO(), mininterval=0, miniters=1)
    bar._time = lambda: now[0]
    bar.reset()
    for k, t in enumerate([5.0, 6.0, 7.0]):
        now[0] = t
        _advance(bar, k)
    d = bar.format_dict
    rate = d["rate"] or (d["n"] - d["initial"]) / d["elapsed"]
    assert abs((bar.total - bar.n) / rate - 7.0) < 1.5  # 7 images left at 1 s each
    plain = bar.n / t  # what the bar said before: the 5 s of start-up in the rate
    assert (bar.total - bar.n) / plain > 15


@pytest.mark.parametrize("data, message", [
    (b"name\n", None),
    (b"\xef\xbb\xbfname\n", None),  # the byte-order mark is dropped, not glued to the first name
    ("name\n".encode("utf-16"), "is UTF-16 text; save it as UTF-8"),
    ("name\n".encode("utf-16-le"), "holds NUL bytes"),  # no byte-order mark
    ("name\n".encode("utf-32"), "is UTF-32 text"),
    ("n\u00e4me\n".encode("latin-1"), "is not UTF-8 text (byte 1 is 0xe4)"),
])
def test_text_files_are_utf8(tmp_path, data, message):
    from imloc.core.errors import DatasetError
    from imloc.core.textio import read_text

    path = _write(tmp_path / "list.txt", data)
    if message is None:
        assert read_text(path).splitlines() == ["name"]
    else:
        with pytest.raises(DatasetError, match=message.replace("(", r"\(").replace(")", r"\)")):
            read_text(path, "split file", DatasetError)


def test_output_rules(tmp_path):
    """The rules of `imloc.tools.outputs.check_output` on their own: a hard link is the same file, a folder inside a
    protected one counts, a device is refused, --force replaces a foreign file but never an input."""
    from imloc.core.errors import InputError
    from imloc.tools.outputs import check_output

    data = _write(tmp_path / "data" / "list.txt", "x\n")
    os.link(data, tmp_path / "hard.txt")
    with pytest.raises(InputError, match="is the dataset file"):
        check_output(tmp_path / "hard.txt", "results", [("dataset file", data)], force=True)
    with pytest.raises(InputError, match="lies inside the image folder"):
        check_output(tmp_path / "data" / "sub" / "r.txt", "results", folders=[("image folder", tmp_path / "data")])
    with pytest.raises(InputError, match="is not a regular file"):
        check_output("/dev/null", "results")
    foreign = _write(tmp_path / "notes.txt", "my notes\n")
    with pytest.raises(InputError, match="pass --force"):
        check_output(foreign, "results")
    assert check_output(foreign, "results", force=True) == foreign
    assert check_output(_write(tmp_path / "r.txt", "q 1 0 0 0 0 0 0\n# c\n"), "results")  # its own kind


def test_a_lock_left_by_a_killed_run_is_taken_over(env, tmp_path):
    """kill -9 leaves `.NAME.lock` behind, unlocked: the next run takes it (and removes it when done)."""
    out, lock = tmp_path / "q.txt", tmp_path / ".q.txt.lock"
    holder = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
              "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, str(os.getpid()).encode()); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", holder, str(lock)])
    deadline = time.monotonic() + 30
    while not (lock.is_file() and lock.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    rc, _, err = run_process(env.localize(env.photo(), out=out))
    assert rc == 2 and f"is being written by another imloc run (PID {p.pid})" in err, err
    p.kill()
    p.wait()
    assert lock.exists()  # stale, unlocked
    rc, _, err = run_process(env.localize(env.photo(), out=out))
    assert rc == 0 and out.is_file() and not lock.exists(), err


# ------------------------------------------------------------------------------------------------ the RESULTS table


def results_table(work: Path, models: Path) -> str:
    """Every case as its own `imloc` process, plus the kill, lock and pipe rows: the markdown table of
    docs/RESULTS.md "Bad input (issue 22)" and its counts."""
    env = make_env(work, models)
    rows, lost, tracebacks = [], 0, 0
    for k, c in enumerate(CASES):
        try:
            rc, shown, intact = check_case(c, env, work / f"case-{k}", run_process)
            ok = "yes"
        except AssertionError as e:
            rc, shown, intact, ok = "?", f"FAILED: {e}".splitlines()[0], True, "no"
            tracebacks += "Traceback" in str(e)
        lost += not intact
        rows.append((c.group, c.name, rc, shown, "yes" if intact else "NO", ok))
    for sig, engine in ((signal.SIGKILL, "local"), (signal.SIGTERM, "local"), (signal.SIGINT, "local"),
                        (signal.SIGKILL, "ray"), (signal.SIGTERM, "ray"), (signal.SIGINT, "ray")):
        r = kill_pack(env, work / f"kill-{engine}-{int(sig)}", sig, engine)
        try:
            check_killed(r, sig, 2.0 if engine == "local" else 4.0)
            ok = "yes"
        except AssertionError:
            ok = "no"
        lost += not r["intact"]
        tracebacks += "Traceback" in r["err"]
        line = (r["err"].strip().splitlines() or ["(none)"])[-1]
        rows.append(("orphan processes", f"pack ({engine}) {signal.Signals(sig).name}: {len(r['seen'])} "
                     f"descendants, {len(r['survivors'])} alive 3 s later", r["rc"], f"{line} ({r['exit_s']:.2f} s)",
                     "yes" if r["intact"] else "NO", ok))
    rc, err = broken_pipe(env)
    tracebacks += "Traceback" in err
    rows.append(("tracebacks and misleading answers", "imloc info MAP --json into a closed pipe", rc,
                 err.strip() or "(nothing)", "yes", "yes" if rc == 141 and not err else "no"))
    rc, err, first, released = two_runs(env, work / "two-runs")
    tracebacks += "Traceback" in err
    ok = rc == 2 and len(err.strip().splitlines()) == 1 and first == 0 and released
    rows.append(("data loss", "a second pack to the --out a first one is writing", rc, err.strip(),
                 "yes" if first == 0 else "NO", "yes" if ok else "no"))
    header = "| group | case | exit | message (first stderr line, or the outcome) | data safe | as specified |"
    lines = [header, "|---|---|---|---|---|---|"]
    for group, name, rc, shown, safe, ok in rows:
        shown = shown.replace(str(work), "W").replace("|", "\\|")
        lines.append(f"| {group} | {name} | {rc} | {shown[:200]} | {safe} | {ok} |")
    lines.append("")
    lines.append(f"{len(rows)} cases; {lost} lost data; {tracebacks} printed a traceback; "
                 f"{sum(r[-1] != 'yes' for r in rows)} not as specified")
    return "\n".join(lines)


if __name__ == "__main__":
    import tempfile

    sys.path.insert(0, str(TESTS))
    models_dir = Path(os.environ.get("IMLOC_TEST_MODELS", ""))
    if not (models_dir / "manifest.json").is_file():
        sys.exit("set IMLOC_TEST_MODELS to a folder of exported models (the tests' models_dir)")
    with tempfile.TemporaryDirectory(prefix="imloc-bad-input-") as tmp:
        print(results_table(Path(tmp), models_dir))
