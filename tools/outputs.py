"""Where commands write: `claim` checks every output path before a run starts and holds them while it writes.

- An output is never one of the run's inputs: the same file by device and inode (a link or another spelling of the
  path counts), --force or not.
- An output never lies inside a folder the run reads as a whole: the models folder, a dataset's image folders.
- An existing file that is not this command's own kind of output (`KINDS`: a map for `pack`, a results file for
  `localize`, JSON for `--json` and the models' manifest.json, a PNG for `plot`; for folders, one the command wrote
  before or an empty one) is replaced only with --force.
- One run writes an output at a time: the claim holds an exclusive lock (flock) on `.NAME.lock` beside the output,
  which the kernel releases when the run ends however it ends; a second run writing the same path stops with one
  line instead of silently replacing the first one's output (or being replaced by it).

The files themselves are written atomically (`imloc.core.atomic`), so a run that fails leaves the old ones.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

from imloc.core.errors import InputError

try:
    import fcntl
except ImportError:  # not POSIX: no lock, the other checks still apply
    fcntl = None

HEAD_BYTES = 1 << 16  # what a kind check reads of an existing file
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

Labelled = tuple[str, "str | os.PathLike | None"]  # ("query image", path): the label names it in messages


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(HEAD_BYTES)


def _text_lines(path: Path) -> list[str] | None:
    """The complete lines in the first HEAD_BYTES of a UTF-8 file, or None when that is not UTF-8 text."""
    data = _head(path)
    if len(data) == HEAD_BYTES:  # the last line may be cut off
        data = data[: data.rfind(b"\n") + 1]
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return None
    return None if "\x00" in text else text.splitlines()


def _is_map(path: Path) -> bool:
    from imloc.runtime.mapfile.format import MAGIC

    data = _head(path)
    return not data or data.startswith(MAGIC)


def _is_results(path: Path) -> bool:
    """hloc results lines (`name qw qx qy qz tx ty tz`), `#` comments, or nothing."""
    lines = _text_lines(path)
    if lines is None:
        return False
    for line in lines:
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            return False
        try:
            [float(v) for v in fields[1:]]
        except ValueError:
            return False
    return True


def _is_json(path: Path) -> bool:
    lines = _text_lines(path)
    if lines is None:
        return False
    text = "\n".join(lines).lstrip()
    return not text or text[0] in "{["


def _is_png(path: Path) -> bool:
    data = _head(path)
    return not data or data.startswith(PNG_SIGNATURE)


def _folder_holding(*names: str) -> Callable[[Path], bool]:
    """An empty folder, or one holding any of `names` (what the command itself leaves there)."""
    def check(path: Path) -> bool:
        return not any(path.iterdir()) or any((path / n).exists() for n in names)

    return check


# kind -> (what it is, in messages; whether it is a folder; the check of an existing path)
KINDS: dict[str, tuple[str, bool, Callable[[Path], bool]]] = {
    "map": ("an imloc map", False, _is_map),
    "results": ("a results file (hloc format)", False, _is_results),
    "json": ("a JSON file", False, _is_json),
    "png": ("a PNG image", False, _is_png),
    "tiles": ("a tile set folder (tiles.json)", True, _folder_holding("tiles.json")),
    "demo": ("an imloc demo work folder", True, _folder_holding("summary.json", "scene/synthetic.json")),
    "cache": ("a depth cache folder", True, lambda path: True),  # keyed files of its own: any folder will do
}


def file_id(path: str | os.PathLike) -> tuple[int, int] | None:
    """(device, inode) of an existing path (links followed), else None."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(path))


def check_output(path: str | os.PathLike, kind: str, inputs: Iterable[Labelled] = (),
                 folders: Iterable[Labelled] = (), force: bool = False, option: str = "--out") -> Path:
    """`path` as given when it may be written by this run, else InputError naming the rule (module docstring).
    inputs: (label, path) of what the run reads; folders: (label, folder) nothing may be written inside."""
    what, is_folder, own_kind = KINDS[kind]
    path = Path(path)
    target = file_id(path)
    if target is not None:  # only an existing path can be an input
        for label, other in inputs:
            if other is not None and file_id(other) == target:
                raise InputError(f"{option} {path} is the {label} {other}: refusing to overwrite an input")
    real = _real(path)
    for label, folder in folders:
        if folder is not None and Path(folder).is_dir() and real.is_relative_to(_real(folder)):
            raise InputError(f"{option} {path} lies inside the {label} {folder}: write it elsewhere")
    if path.exists():
        if not path.is_dir() and not path.is_file():  # a device or a pipe: not something to replace
            raise InputError(f"{option} {path} is not a regular file; give a file name")
        if path.is_dir() != is_folder:
            raise InputError(f"{option} {path} is {'a file' if is_folder else 'a folder'}; "
                             f"give {'a folder' if is_folder else 'a file name'}")
        if not force and not own_kind(path):
            raise InputError(f"{option} {path} exists and is not {what}"
                             f"{' (nor empty)' if is_folder else ''}; pass --force to replace it")
    return path


@contextmanager
def claim(outputs: Iterable[tuple[str | os.PathLike | None, str, str]], inputs: Iterable[Labelled] = (),
          folders: Iterable[Labelled] = (), force: bool = False) -> Iterator[None]:
    """Check each (path, kind, option) of `outputs` (None: no such output this run), create its folder, and hold
    its lock for the block."""
    outputs = [(Path(p), kind, option) for p, kind, option in outputs if p is not None]
    inputs, folders = list(inputs), list(folders)
    for path, kind, option in outputs:
        check_output(path, kind, inputs, folders, force, option)
    with ExitStack() as stack:
        for path, _, option in outputs:
            path.parent.mkdir(parents=True, exist_ok=True)
            stack.enter_context(_locked(path, option))
        yield


def add_force_argument(parser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="replace an existing output that is not this command's own kind of file")


@contextmanager
def _locked(path: Path, option: str) -> Iterator[None]:
    if fcntl is None:
        yield
        return
    lock = path.parent / f".{path.name}.lock"
    for _ in range(10):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            raise InputError(f"{option} {path} is being written by another imloc run"
                             f"{f' (PID {holder})' if holder.isdigit() else ''}; wait for it to end or write "
                             "elsewhere") from None
        if file_id(lock) == (os.fstat(fd).st_dev, os.fstat(fd).st_ino):
            break  # the file we locked is still the lock (its last holder did not remove it meanwhile)
        os.close(fd)
    else:
        raise InputError(f"cannot lock {lock}")
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        try:
            os.unlink(lock)
        except OSError:
            pass
        os.close(fd)


def image_folders(images: Iterable[str | os.PathLike], roots: Iterable[str | os.PathLike],
                  label: str) -> list[Labelled]:
    """The folders `images` lie in, as `claim` folders, but for those that are (or hold) a dataset root: the folder
    of a list file or a dataset's own folder, where its outputs go by custom (a rig list beside its images)."""
    roots = [_real(r) for r in roots]
    out = []
    for d in sorted({Path(p).parent for p in images}):
        real = _real(d)
        if not any(r.is_relative_to(real) for r in roots):
            out.append((label, d))
    return out


def dataset_paths(dataset, path: str | os.PathLike) -> tuple[list[Labelled], list[Labelled]]:
    """(inputs, folders) of a dataset for `claim`: its list file (when `path` is one) and every image, and the
    folders its images lie in (`image_folders`: not its root)."""
    path = Path(path)
    inputs: list[Labelled] = [("dataset file", path)] if path.is_file() else []
    images = [f.image_path for f in (*dataset.mapping, *dataset.queries)]
    inputs += [("dataset image", p) for p in images]
    roots = [dataset.root, path.parent if path.is_file() else path]
    return inputs, image_folders(images, roots, f"image folder of dataset {dataset.name}")
