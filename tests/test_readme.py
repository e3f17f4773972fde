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
