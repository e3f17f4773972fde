"""What several commands and benchmarks share: the default 7-Scenes scene, the dataset formats a command
accepts, and getting the models and maps they need into a work folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from imloc.core.errors import ImlocError, InputError
from imloc.maps.readers import FORMATS

REPO = Path(__file__).resolve().parents[1]
# The 7-Scenes redkitchen scene beside the checkout (as tests/fixtures_data.py finds it), or $IMLOC_7SCENES.
DEFAULT_DATA = Path(os.environ.get("IMLOC_7SCENES", REPO.parent / "shared" / "data" / "7scenes-redkitchen"))
DATASET_FORMATS = (*FORMATS, "auto")  # what --format accepts: a reader, or detection
RETRIEVAL = "retrieval"  # in a list of needed models: any retrieval model will do (the default one is exported)


def check_limit(limit: int | None) -> None:
    """`--limit N` (localize, benchmarks) must be at least 1: a slice [:-1] silently dropped the last query."""
    if limit is not None and limit < 1:
        raise InputError(f"--limit must be at least 1, got {limit}")


def matcher_models(matcher: str) -> list[str]:
    """The graphs a matcher pipeline runs; InputError for an unknown pipeline."""
    from imloc.runtime.matching import pipeline_models

    return pipeline_models(matcher)


def missing_models(models_dir: Path, names: list[str]) -> list[str]:
    """`names` (RETRIEVAL for any retrieval model) that the models folder lacks, in order."""
    models = {}
    if (Path(models_dir) / "manifest.json").is_file():
        from imloc.runtime.manifest import read_manifest

        models = read_manifest(models_dir)["models"]
    have = set(models) | {n.replace("-", "_") for n in models}
    if any(e.get("kind") == "retrieval" for e in models.values()):
        have.add(RETRIEVAL)
    return [n for n in dict.fromkeys(names) if n not in have]


def ensure_models(models_dir: Path, names: list[str], explicit: bool = False, keypoints: int | None = None,
                  why: str = "") -> None:
    """Export `names` (RETRIEVAL: the default retrieval model) into `models_dir` unless it has them already.
    A folder the user gave (`explicit`) must be complete. Extractors get `keypoints` keypoints when given
    (else their default); `why` ends the "lacks" message (e.g. " for matcher xfeat+mnn")."""
    models_dir = Path(models_dir)
    missing = missing_models(models_dir, names)
    if not missing:
        return
    if explicit:
        raise InputError(f"models folder {models_dir} lacks {', '.join(missing)}{why} "
                         "(run `imloc export` into it, or leave --models out to export into the work folder)")
    try:
        import torch  # noqa: F401  (exporting needs it; running the models does not)
    except ImportError:
        raise ImlocError("exporting the models needs torch: pip install -e \".[export]\" (or pass --models DIR "
                         "with exported models)") from None
    from imloc.export import registry
    from imloc.export.models.default_retrieval import DEFAULT_NAME
    from imloc.export.onnx_export import export_model

    missing = [DEFAULT_NAME if n == RETRIEVAL else n for n in missing]
    for i, name in enumerate(missing):
        spec = registry.get_spec(name)
        conf = {"num_keypoints": keypoints} if keypoints and "num_keypoints" in spec.default_conf else {}
        print(f"  exporting {name} ({i + 1}/{len(missing)}) into {models_dir}", file=sys.stderr, flush=True)
        export_model(name, models_dir, conf=conf, log=lambda m: None)


def ensure_map(path: Path, dataset: Path, fmt: str, split: str | None, preset: str, depth: str, models: Path,
               quiet: bool = False) -> Path:
    """`imloc pack` the dataset's mapping frames into `path` unless that file exists."""
    path = Path(path)
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    argv = ["pack", str(dataset), "--format", fmt, "--preset", preset, "--depth", depth,
            "--out", str(path), "--models", str(models)] + (["--split", split] if split else [])
    if depth != "sensor":  # bench accuracy re-uses a triangulated map's per-image depth for the fused one
        argv.append("--keep-cache")
    # A child process: the packer forks worker pools, which must not inherit this process's ORT threads
    # (nor torch's, after an export).
    done = subprocess.run([sys.executable, "-m", "imloc.tools.cli", *argv, *(["--quiet"] if quiet else [])],
                          stdout=sys.stderr, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise InputError(f"`imloc {' '.join(argv)}` failed: {last}")
    return path


def progress_bar(iterable=None, **kwargs):
    """tqdm's progress bar (`kwargs` are tqdm's); where tqdm is not installed (the device install), a silent stand-in
    with the methods `imloc localize` calls, so localizing needs nothing of the workstation install."""
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:
        return _NoProgressBar(iterable)
    return tqdm(iterable, **kwargs)


class _NoProgressBar:
    def __init__(self, iterable=None):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **values) -> None:
        pass

    def write(self, text: str, file=None) -> None:
        print(text, file=file or sys.stderr)

    def close(self) -> None:
        pass
