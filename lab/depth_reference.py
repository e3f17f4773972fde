"""Probe: a map's stored depth against a reference map's depth of the same images (RESULTS "Sparse captures", "What
mic-sparse8's depth lacks"), and maps whose depth is swapped for the reference's, to localize with.

argv: DATASET MAP REFERENCE [MODE OUT MODELS]. Prints, per image both maps hold, the share of cells with depth in
each and the relative difference where both have it (median, p90, share above 5 %), then the same over all images.
With MODE and OUT, writes a map of DATASET's (list format) map images at MAP's preset whose depth is:
`reference` the reference's; `accuracy` the reference's where MAP has depth (MAP's holes kept); `completeness` MAP's,
the reference's in MAP's holes. MODELS: the models folder whose retrieval model describes the map. Then
`imloc bench ablation DATASET --format list ... --variants default='{"map": MAP}' swap='{"map": OUT}'`.
"""

import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from imloc.maps import builder
from imloc.maps.builder import GridDepth
from imloc.maps.describe import describe_map
from imloc.maps.presets import preset
from imloc.maps.readers import read_dataset
from imloc.runtime.mapfile.reader import open_map


def depths(map_path: str, reference: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(MAP's depth of image `name`, the reference's on MAP's grid)."""
    with open_map(map_path) as a, open_map(reference) as b:
        own, ref = a.depth(a.names.index(name)), b.depth(b.names.index(name))
    if ref.shape != own.shape:
        ref = cv2.resize(ref, own.shape[::-1], interpolation=cv2.INTER_NEAREST)
    return own, ref


class Swapped(GridDepth):
    """Depth loader of one image: MAP's and the reference's depth combined by MODE."""

    def __init__(self, map_path: str, reference: str, name: str, mode: str, depth_size: int):
        self.map_path, self.reference, self.name, self.mode, self.depth_size = map_path, reference, name, mode, \
            depth_size

    def __call__(self) -> np.ndarray:
        own, ref = depths(self.map_path, self.reference, self.name)
        if self.mode == "reference":
            return ref
        if self.mode == "accuracy":
            return np.where(own > 0, ref, 0).astype(np.float32)
        return np.where(own > 0, own, ref).astype(np.float32)


def compare(map_path: str, reference: str) -> None:
    with open_map(map_path) as a, open_map(reference) as b:
        names = [n for n in a.names if n in set(b.names)]
    if not names:
        sys.exit(f"{map_path} and {reference} hold no image of the same name")
    every = []
    for name in names:
        own, ref = depths(map_path, reference, name)
        both = (own > 0) & (ref > 0)
        rel = np.abs(own[both] / ref[both] - 1) if both.any() else np.zeros(0)
        every.append(rel)
        print(f"{name}: depth in {np.mean(own > 0):.3f} / {np.mean(ref > 0):.3f} of the cells" + (
            f", relative difference median {100 * np.median(rel):.2f} %, p90 {100 * np.percentile(rel, 90):.1f} %, "
            f"> 5 % {100 * np.mean(rel > 0.05):.1f} %" if len(rel) else ", none in common"))
    rel = np.concatenate(every)
    if len(rel):
        print(f"all: relative difference median {100 * np.median(rel):.2f} %, p90 {100 * np.percentile(rel, 90):.1f} "
              f"%, > 5 % {100 * np.mean(rel > 0.05):.1f} %")


def write(dataset: str, map_path: str, reference: str, mode: str, out: str, models: str) -> None:
    if mode not in ("reference", "accuracy", "completeness"):
        sys.exit(f"MODE must be reference, accuracy or completeness, got {mode!r}")
    if Path(out).resolve() in {Path(map_path).resolve(), Path(reference).resolve()}:
        sys.exit(f"OUT {out} is one of the input maps: name another file")
    with open_map(map_path) as a:
        name = a.meta.get("preset")
    if name is None:
        sys.exit(f"{map_path} names no preset")
    settings = preset(name)
    frames = [replace(f, depth_loader=Swapped(map_path, reference, f.name, mode, settings.depth_size))
              for f in read_dataset(dataset, "list", None).mapping]
    meta = {"preset": name, "created": {"depth": "triangulate", "source": {"path": dataset, "format": "list"},
                                        "depth_swap": {"mode": mode, "map": map_path, "reference": reference}}}
    done = builder.pack(frames, out, settings, meta=meta, progress=False, workers=1,
                        finalize=lambda staging: describe_map(staging, models, progress=False))
    print(f"wrote {done.path}: {done.num_images} images, {done.num_bytes} bytes")


if __name__ == "__main__":
    if len(sys.argv) not in (4, 7):
        sys.exit(__doc__)
    compare(sys.argv[2], sys.argv[3])
    if len(sys.argv) == 7:
        write(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5], sys.argv[6])
