"""Map presets (full, micro, nano), byte sizes like `2MB`, and the budget solver's ladder.

The ladder follows the method's compression findings, cheapest loss first: lower the depth
resolution; then moderate JPEG XL quality and RGB resolution (quality 30 or half resolution barely
hurt); drop keyframes last (that hurts at once).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, replace

from imloc.core.errors import InputError
from imloc.maps.codecs import DEPTH_BITS_ALLOWED

DEPTH_RANGES = ("image", "fixed")  # see codecs.stored_depth_range


@dataclass(frozen=True)
class MapSettings:
    """How map images are stored: longest side of RGB and depth (pixels), JPEG XL quality,
    depth bits and the frame stride (keep every `stride`-th frame in filename order)."""

    rgb_size: int = 560
    quality: int = 90
    depth_size: int = 560
    depth_bits: int = 8
    stride: int = 1
    depth_range: str = "image"  # "image": codes span each image's own depth range; "fixed": 0.25-128 m (v1)

    def __post_init__(self) -> None:
        for field in ("rgb_size", "depth_size", "stride"):
            if not isinstance(getattr(self, field), int) or getattr(self, field) < 1:
                raise InputError(f"{field} must be a positive integer, got {getattr(self, field)!r}")
        if not 1 <= self.quality <= 100:
            raise InputError(f"JPEG XL quality must be in 1..100, got {self.quality}")
        if self.depth_bits not in DEPTH_BITS_ALLOWED:
            raise InputError(f"depth bits must be one of {DEPTH_BITS_ALLOWED}, got {self.depth_bits}")
        if self.depth_range not in DEPTH_RANGES:
            raise InputError(f"depth range must be one of {', '.join(DEPTH_RANGES)}, got {self.depth_range!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        s = f"RGB {self.rgb_size} q{self.quality}, depth {self.depth_size} ({self.depth_bits} bit)"
        return s + (f", 1 of every {self.stride} frames" if self.stride > 1 else ", every frame")


PRESETS: dict[str, MapSettings] = {
    "full": MapSettings(rgb_size=560, quality=90, depth_size=560),
    # The method's micro stores RGB at 280 px; 420 px (same q30, depth 70) is better on all four development sets
    # by pairs (castle 10.2 -> 2.8 cm, templeRing 0.28 -> 0.20 cm, mic 1.9 -> 1.6 cm, 7-Scenes a tie) at 1.1-1.4x
    # the bytes, still 58-77x smaller than the hloc map (docs/RESULTS.md, "Where micro loses: its RGB")
    "micro": MapSettings(rgb_size=420, quality=30, depth_size=70),
    "nano": MapSettings(rgb_size=420, quality=30, depth_size=70, stride=8),
}


def preset(name: str) -> MapSettings:
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]


def budget_ladder(depth_bits: int = 8) -> list[MapSettings]:
    """Candidate settings from best to smallest, in the order the budget solver tries them."""
    full = replace(PRESETS["full"], depth_bits=depth_bits)
    rungs = [replace(full, depth_size=d) for d in (560, 280, 140, 70)]
    for rgb, q in ((560, 70), (560, 50), (420, 50), (420, 30), (280, 30)):  # micro's RGB, then smaller
        rungs.append(replace(full, rgb_size=rgb, quality=q, depth_size=70))
    smallest = rungs[-1]  # RGB 280 q30, depth 70: frames are dropped only once every image is this small
    rungs += [replace(smallest, stride=s) for s in (2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)]
    return rungs


_UNITS = {
    "": 1, "b": 1,
    "k": 1000, "kb": 1000, "m": 1000**2, "mb": 1000**2, "g": 1000**3, "gb": 1000**3,
    "kib": 1024, "mib": 1024**2, "gib": 1024**3,
}  # fmt: skip


def parse_size(text: str) -> int:
    """'2MB' -> 2000000, '500KB' -> 500000, '1.5MiB' -> 1572864, '4096' -> 4096 (decimal KB/MB/GB,
    binary KiB/MiB/GiB)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise InputError(f"cannot read size {text!r}: use e.g. 2MB, 500KB, 1.5MiB or a byte count")
    size = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if size < 1:
        raise InputError(f"size must be positive, got {text!r}")
    return size


def format_size(nbytes: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.2f} {unit}"
    return f"{nbytes} B"


class BudgetEstimator:
    """Estimates the map size of candidate settings from a few sample frames, encoding each sample
    once per distinct (RGB size, quality) and per distinct depth size, not once per candidate.

    `samples` are (uint8 RGB HxWx3, float32 depth HxW or None) pairs at the dataset's resolution.
    """

    def __init__(
        self, samples: list, num_frames: int, per_image_overhead: int, fixed_overhead: int, depth_bits: int = 8
    ):
        if not samples:
            raise InputError("the budget solver needs at least one frame")
        self.samples = samples
        self.num_frames = num_frames
        self.per_image_overhead = per_image_overhead
        self.fixed_overhead = fixed_overhead
        self.depth_bits = depth_bits
        self._rgb: dict[tuple[int, int], float] = {}
        self._depth: dict[tuple[int, int], float] = {}

    def rgb_bytes(self, s: MapSettings) -> float:
        from imloc.maps.codecs import encode_rgb, resize_rgb

        key = (s.rgb_size, s.quality)
        if key not in self._rgb:
            sizes = [len(encode_rgb(resize_rgb(img, s.rgb_size), s.quality)) for img, _ in self.samples]
            self._rgb[key] = sum(sizes) / len(sizes)
        return self._rgb[key]

    def depth_bytes(self, s: MapSettings) -> float:
        from imloc.maps.codecs import encode_depth, resize_depth, stored_depth_range, stored_size

        key = (s.depth_size, s.depth_bits, s.depth_range)
        if key not in self._depth:
            sizes = []
            for _, depth in self.samples:
                if depth is None:
                    continue
                w, h = stored_size(depth.shape[1], depth.shape[0], s.depth_size)
                small = resize_depth(depth, w, h)
                sizes.append(len(encode_depth(small, s.depth_bits, stored_depth_range(small, s.depth_range))))
            self._depth[key] = sum(sizes) / len(sizes) if sizes else 0.0
        return self._depth[key]

    def kept(self, s: MapSettings) -> int:
        return -(-self.num_frames // s.stride)

    def total(self, s: MapSettings) -> int:
        per_image = self.rgb_bytes(s) + self.depth_bytes(s) + self.per_image_overhead
        return int(self.fixed_overhead + self.kept(s) * per_image)


def choose_settings(
    estimator: BudgetEstimator, budget: int, margin: float = 0.03, start: MapSettings | None = None
) -> MapSettings:
    """The first rung of the ladder (from `start`'s rung on, if given) whose estimated size is at most
    (1 - margin) * budget; InputError if even the smallest cannot fit."""
    ladder = budget_ladder(start.depth_bits if start else estimator.depth_bits)
    first = ladder.index(start) if start in ladder else 0
    for s in ladder[first:]:
        if estimator.total(s) <= (1.0 - margin) * budget:
            return s
    smallest = ladder[-1]
    raise InputError(
        f"budget {format_size(budget)} cannot fit this map: the smallest setting ({smallest.describe()}, "
        f"{estimator.kept(smallest)} image(s)) needs about {format_size(estimator.total(smallest))}"
    )


def next_rung(s: MapSettings) -> MapSettings | None:
    ladder = budget_ladder(s.depth_bits)
    i = ladder.index(s)
    return ladder[i + 1] if i + 1 < len(ladder) else None
