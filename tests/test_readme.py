"""Every code block of README.md is checked: Python blocks run against the synthetic room's map, shell blocks
parse (`bash -n`) and each `imloc ...` command in them parses with the real CLI parser."""

import re
import shlex
import subprocess
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def blocks(language: str) -> list[str]:
    return [code for lang, code in BLOCK.findall(README.read_text()) if lang == language]


def test_every_block_has_a_checked_language():
    languages = {lang for lang, _ in BLOCK.findall(README.read_text())}
    assert languages <= {"python", "bash", "text"}, languages  # text: formats, not run
    assert blocks("python") and blocks("bash")


def test_python_blocks_run_on_the_synthetic_room(room, tmp_path, monkeypatch):
    from imloc.maps.readers import read_dataset
    from photo_testdata import write_photo

    listing, map_path, models = room
    q = read_dataset(listing, "list").queries[0]
    (tmp_path / "scene.imloc").symlink_to(map_path)
    (tmp_path / "models").symlink_to(models)
    write_photo(tmp_path / "query.jpg", q.load_image(), q.camera.params[0], orientation=1)
    monkeypatch.chdir(tmp_path)
    for code in blocks("python"):
        namespace: dict = {}
        exec(compile(code, "README.md", "exec"), namespace)
        if "res" in namespace:
            assert namespace["res"].success, (namespace["res"].status, namespace["res"].message)
        if "camera" in namespace:  # EXIF intrinsics of the room's camera
            assert abs(namespace["camera"].params[0] - q.camera.params[0]) < 0.5


def imloc_commands(code: str) -> list[list[str]]:
    """The `imloc ...` commands of a shell block (joined continuation lines, split at && ; |)."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        for part in re.split(r"&&|;|\|", line):
            words = shlex.split(part, comments=True)
            if words and words[0] == "imloc":
                out.append(words[1:])
    return out


@pytest.mark.parametrize("code", blocks("bash"))
def test_shell_blocks_parse(code):
    assert subprocess.run(["bash", "-n"], input=code, text=True).returncode == 0
    from imloc.tools.cli import build_parser

    for argv in imloc_commands(code):
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:
            pytest.fail(f"README command `imloc {' '.join(argv)}` does not parse (exit {e.code})")


def test_readme_commands_are_found():
    commands = [c for code in blocks("bash") for c in imloc_commands(code)]
    assert {c[0] for c in commands} >= {"demo", "export", "pack", "localize"}


# ------------------------------------------------------------------------------------------- every command line runs

TABLE_CELL = re.compile(r"^\| `(imloc [^`]*)` \|", re.M)


def readme_command_lines() -> list[str]:
    """Every `imloc` command line the README shows: those of its shell blocks and the first column of its command
    table (a synopsis, as written: `\\|` is an alternative)."""
    text = README.read_text()
    shell = ["imloc " + " ".join(argv) for code in blocks("bash") for argv in imloc_commands(code)]
    table = [cell.replace("\\|", "|") for cell in TABLE_CELL.findall(text)]
    return list(dict.fromkeys(shell + table))


# README line -> what the test runs, in this order, in one work folder: the README's own paths (models/, kitchen.imloc,
# IMG_0001.jpg, photos/, ...) as they are, its datasets replaced by the synthetic room (ROOM, a `list` file), and for
# a synopsis one choice per alternative. `imloc demo` and the benchmark row are sized down (their options only).
ROOM = "{room}"
RUNS = {
    "imloc export --out models/": ["export", "--out", "models/"],
    "imloc export [MODEL...] --out models/": ["export", "xfeat", "--out", "models/"],
    "imloc pack 7scenes-redkitchen --format 7scenes --split s25 --preset micro --models models/ --out kitchen.imloc":
        ["pack", ROOM, "--format", "list", "--preset", "micro", "--models", "models/", "--out", "kitchen.imloc"],
    "imloc localize --map kitchen.imloc --models models/ IMG_0001.jpg IMG_0002.jpg --out poses.txt":
        ["localize", "--map", "kitchen.imloc", "--models", "models/", "IMG_0001.jpg", "IMG_0002.jpg", "--out",
         "poses.txt"],
    "imloc localize --map kitchen.imloc --models models/ photos/ --queries queries.txt --out poses.txt":
        ["localize", "--map", "kitchen.imloc", "--models", "models/", "photos/", "--queries", "queries.txt", "--out",
         "poses.txt"],
    "imloc localize --map kitchen.imloc --models models/ photos/ --out poses.txt":
        ["localize", "--map", "kitchen.imloc", "--models", "models/", "photos/", "--out", "poses.txt"],
    "imloc pack DATA --format 7scenes|colmap|kapture|cambridge|list|auto [--split S] (--preset full|micro|nano | "
    "--budget 2MB) --depth sensor|triangulate|fused [--models models/] --out scene.imloc":
        ["pack", ROOM, "--format", "list", "--preset", "micro", "--depth", "sensor", "--models", "models/", "--out",
         "scene.imloc"],
    "imloc info scene.imloc [--json]": ["info", "scene.imloc", "--json"],
    "imloc describe scene.imloc --models models/ [--retrieval NAME]":
        ["describe", "scene.imloc", "--models", "models/"],
    "imloc tile scene.imloc --size 100m --out tiles/": ["tile", "scene.imloc", "--size", "100m", "--out", "tiles/"],
    "imloc localize --map scene.imloc --models models/ PATH... [--out results.txt]":
        ["localize", "--map", "scene.imloc", "--models", "models/", ROOM, "--out", "results.txt"],
    "imloc eval results.txt DATA --format ... [--json]": ["eval", "results.txt", ROOM, "--format", "list", "--json"],
    "imloc plot cdf results.txt... --dataset DATA --format ... --out cdf.png":
        ["plot", "cdf", "results.txt", "--dataset", ROOM, "--format", "list", "--out", "cdf.png"],
    "imloc bench ransac|export|map|retrieval|runtime|depth|accuracy|ablation|build|scale|footprint [--json FILE]":
        ["bench", "ransac", "--quick", "--methods", "numpy", "--n", "100", "--outliers", "0.5", "--seeds", "1",
         "--no-weighted", "--json", "bench.json"],
    "imloc demo": ["demo", "--workdir", "demo", "--models", "models/", "--frames", "32", "--queries", "2", "--size",
                   "320x240"],
}
MADE = {"models/manifest.json", "kitchen.imloc", "poses.txt", "scene.imloc", "tiles/tiles.json", "results.txt",
        "cdf.png", "bench.json", "demo/summary.json"}  # what the runs above leave behind


def test_every_readme_command_line_has_a_run():
    assert set(readme_command_lines()) == set(RUNS)


def test_every_readme_command_line_runs(room, tmp_path, monkeypatch, capsys):
    """Each README command line, run in order on the synthetic room (RUNS): status 0, and what they write exists."""
    pytest.importorskip("torch")  # `imloc export` is the first line
    from imloc.maps.readers import read_dataset
    from imloc.tools.cli import main
    from photo_testdata import write_photo

    listing = room[0]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "photos").mkdir()
    lines = []
    for k, q in enumerate(read_dataset(listing, "list").queries[:2], start=1):
        for path in (tmp_path / f"IMG_000{k}.jpg", tmp_path / "photos" / f"IMG_000{k}.jpg"):
            write_photo(path, q.load_image(), q.camera.params[0], orientation=1)
        fx, fy, cx, cy = q.camera.params  # the README's query list: COLMAP pixel convention
        lines.append(f"IMG_000{k}.jpg PINHOLE {q.camera.width} {q.camera.height} {fx} {fy} {cx + 0.5} {cy + 0.5}")
    (tmp_path / "queries.txt").write_text("\n".join(lines) + "\n")
    for line, argv in RUNS.items():
        argv = [str(listing) if a == ROOM else a for a in argv]
        rc = main([*argv, *(["--quiet"] if argv[0] in ("pack", "localize", "describe") else [])])
        err = capsys.readouterr().err
        assert rc == 0, f"README `{line}` (run as imloc {' '.join(argv)}) exited {rc}: {err[-500:]}"
        assert "Traceback" not in err
    missing = [p for p in sorted(MADE) if not (tmp_path / p).is_file()]
    assert not missing, missing
    assert len((tmp_path / "poses.txt").read_text().splitlines()) == 2  # the folder of 2 photos, the last run
