"""Map depth against a reference depth (exact renders, sensor depth), as `imloc bench depth` reports it.

At the stored depth grid (the builder's downsizing, `codecs.resize_depth`): completeness (share of the
reference-valid cells with an estimate) and relative error, split into cells holding a triangulated keypoint
and cells the fill interpolated between them; the error of the stored map depth (estimate quantized to the
8-bit log code) and the error quantization alone adds (the reference quantized and decoded). At the
keypoints themselves (image pixels, before any grid): the triangulated share and the error. Every figure
also per distance band of the reference depth.

Relative error is (estimate - reference) / reference; summaries are of its absolute value, `bias` is the
signed median.
"""

from __future__ import annotations

import numpy as np
from imloc.core.errors import InputError
from imloc.maps import codecs
from imloc.runtime.mapfile.codecs import dequantize_depth

BAND_FACTORS = (0.71, 0.84, 1.0, 1.19, 1.41)  # band edges relative to the scene's median depth (2^(k/4))
ERROR_STEPS = (0.01, 0.02, 0.05)
GRID_PARTS = ("estimate", "keypoint_cells", "fill_cells", "stored", "quantization")


def summarize(signed: np.ndarray) -> dict:
    """{n, median, p90, bias, under_1pct, under_2pct, under_5pct} of signed relative errors."""
    a = np.abs(signed)
    out: dict = {"n": int(len(a))}
    if not len(a):
        return out | dict.fromkeys(["median", "p90", "bias", *(f"under_{round(s * 100)}pct" for s in ERROR_STEPS)])
    out |= {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "bias": float(np.median(signed))}
    return out | {f"under_{round(s * 100)}pct": float(np.mean(a < s)) for s in ERROR_STEPS}


def band_edges(median_depth: float, factors=BAND_FACTORS, metres=None) -> np.ndarray:
    """[0, e1, ..., inf]: edges in metres, from factors of the median depth or given in metres."""
    inner = np.asarray(metres if metres is not None else np.asarray(factors) * median_depth, np.float64)
    if len(inner) and (np.any(inner <= 0) or np.any(np.diff(inner) <= 0)):
        raise InputError(f"distance band edges must be positive and increasing, got {inner.tolist()}")
    return np.r_[0.0, inner, np.inf]


def band_labels(edges: np.ndarray, median_depth: float | None = None) -> list[str]:
    """'a-b m' per band, led by the factors of the median depth when given."""

    def span(lo: float, hi: float, unit: str) -> str:
        if lo == 0:
            return f"<{hi:.3g}{unit}"
        return f"{lo:.3g}-{hi:.3g}{unit}" if np.isfinite(hi) else f">{lo:.3g}{unit}"

    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = span(lo, hi, " m")
        out.append(f"{span(lo / median_depth, hi / median_depth, 'x')} ({m})" if median_depth else m)
    return out


def sample_reference(ref: np.ndarray, xy: np.ndarray, max_spread: float = 0.1) -> np.ndarray:
    """Reference depth at subpixel `xy [K, 2]` (pixel centres at integers): bilinear where the 4 neighbours are
    valid and agree within `max_spread`, else the nearest pixel (0 outside the image)."""
    h, w = ref.shape
    x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    q = np.stack([ref[y0, x0], ref[y0, x0 + 1], ref[y0 + 1, x0], ref[y0 + 1, x0 + 1]], 1).astype(np.float64)
    bil = (q[:, 0] * (1 - fx) * (1 - fy) + q[:, 1] * fx * (1 - fy) + q[:, 2] * (1 - fx) * fy + q[:, 3] * fx * fy)
    smooth = (q.min(1) > 0) & (q.max(1) <= (1 + max_spread) * q.min(1))
    xn, yn = np.clip(np.rint(x).astype(np.int64), 0, w - 1), np.clip(np.rint(y).astype(np.int64), 0, h - 1)
    out = np.where(smooth, bil, ref[yn, xn])
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    return np.where(inside, out, 0.0)


def keypoint_cells(keypoints: np.ndarray, keypoint_depth: np.ndarray, width: int, height: int,
                   grid_w: int, grid_h: int) -> np.ndarray:
    """bool [grid_h, grid_w]: cells holding a triangulated keypoint (the pipeline's image-to-grid mapping)."""
    mask = np.zeros((grid_h, grid_w), bool)
    kp = keypoints[keypoint_depth > 0].astype(np.float64)
    g = (kp + 0.5) * np.array([grid_w / width, grid_h / height]) - 0.5
    cx, cy = np.rint(g[:, 0]).astype(np.int64), np.rint(g[:, 1]).astype(np.int64)
    ok = (cx >= 0) & (cx < grid_w) & (cy >= 0) & (cy < grid_h)
    mask[cy[ok], cx[ok]] = True
    return mask


class _Errors:
    """Signed relative errors with the band index of each."""

    def __init__(self) -> None:
        self.signed: list[np.ndarray] = []
        self.band: list[np.ndarray] = []

    def add(self, est: np.ndarray, ref: np.ndarray, band: np.ndarray) -> None:
        self.signed.append(((est.astype(np.float64) - ref) / ref).ravel())
        self.band.append(band.ravel())

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.signed:
            return np.zeros(0), np.zeros(0, np.int64)
        return np.concatenate(self.signed), np.concatenate(self.band)

    def report(self, num_bands: int) -> tuple[dict, list[dict]]:
        s, b = self.arrays()
        return summarize(s), [summarize(s[b == k]) for k in range(num_bands)]


class DepthQuality:
    """Accumulates one dataset's images: `add_keypoints` once per image, `add_grid` per image and grid."""

    def __init__(self, edges: np.ndarray) -> None:
        self.edges = np.asarray(edges, np.float64)
        self.nb = len(self.edges) - 1
        self.kp = _Errors()
        self.kp_counts = np.zeros((2, self.nb), np.int64)  # observed keypoints with a reference, triangulated
        self.grids: dict[str, dict] = {}

    def band(self, depth: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.edges, depth, side="right") - 1, 0, self.nb - 1)

    def add_keypoints(self, ref_full: np.ndarray, keypoints: np.ndarray, keypoint_depth: np.ndarray) -> None:
        if not len(keypoints):
            return
        ref = sample_reference(ref_full, keypoints)
        have_ref = ref > 0
        band = self.band(ref)
        np.add.at(self.kp_counts[0], band[have_ref], 1)
        ok = have_ref & (keypoint_depth > 0)
        np.add.at(self.kp_counts[1], band[ok], 1)
        self.kp.add(keypoint_depth[ok], ref[ok], band[ok])

    def add_grid(self, name: str, est: np.ndarray, ref_full: np.ndarray, keypoints: np.ndarray,
                 keypoint_depth: np.ndarray) -> None:
        gh, gw = est.shape
        g = self.grids.setdefault(name, {"size": [gw, gh], "counts": np.zeros((3, self.nb), np.int64),
                                         **{p: _Errors() for p in GRID_PARTS}})
        if g["size"] != [gw, gh]:
            raise InputError(f"grid {name}: images have depth grids {g['size']} and {[gw, gh]}; one size per grid")
        ref = codecs.resize_depth(ref_full, gw, gh)  # the builder's downsizing of the reference
        h, w = ref_full.shape
        kcell = keypoint_cells(keypoints, keypoint_depth, w, h, gw, gh)
        valid, have = ref > 0, est > 0
        band = self.band(ref)
        both = valid & have
        for row, mask in enumerate((valid, both, both & kcell)):
            np.add.at(g["counts"][row], band[mask], 1)
        g["estimate"].add(est[both], ref[both], band[both])
        g["keypoint_cells"].add(est[both & kcell], ref[both & kcell], band[both & kcell])
        g["fill_cells"].add(est[both & ~kcell], ref[both & ~kcell], band[both & ~kcell])
        stored = _stored(est)  # what the builder stores: 8-bit codes over the image's own range
        g["stored"].add(stored[both], ref[both], band[both])
        quant = _stored(ref)
        g["quantization"].add(quant[valid], ref[valid], band[valid])

    def report(self, median_depth: float | None = None) -> dict:
        labels = band_labels(self.edges, median_depth)
        bands = [{"band": lab, "lo_m": float(lo), "hi_m": float(hi) if np.isfinite(hi) else None}
                 for lab, lo, hi in zip(labels, self.edges[:-1], self.edges[1:])]
        kp_all, kp_bands = self.kp.report(self.nb)
        obs, tri = self.kp_counts
        out = {"bands": bands, "keypoints": {
            "observed": int(obs.sum()), "triangulated_share": _share(tri.sum(), obs.sum()), "error": kp_all,
            "bands": [{"observed": int(o), "triangulated_share": _share(t, o), "error": e}
                      for o, t, e in zip(obs, tri, kp_bands)]}, "grids": {}}
        for name, g in self.grids.items():
            valid, both, kboth = g["counts"]
            parts = {p: g[p].report(self.nb) for p in GRID_PARTS}
            row = {"grid_size": g["size"], "reference_cells": int(valid.sum()),
                   "completeness": _share(both.sum(), valid.sum()),
                   "completeness_keypoint_cells": _share(kboth.sum(), valid.sum()),
                   "completeness_fill_cells": _share(both.sum() - kboth.sum(), valid.sum())}
            row |= {p: parts[p][0] for p in GRID_PARTS}
            row["bands"] = [{"reference_cells": int(valid[k]), "completeness": _share(both[k], valid[k]),
                             "completeness_keypoint_cells": _share(kboth[k], valid[k]),
                             **{p: parts[p][1][k] for p in GRID_PARTS}} for k in range(self.nb)]
            out["grids"][name] = row
        return out

    def curves(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{"keypoints" | grid name | grid name + "/quantization": (|relative error|, band)} for CDF plots."""
        out = {"keypoints": self.kp.arrays()}
        for name, g in self.grids.items():
            out[name] = g["estimate"].arrays()
            out[f"{name}/quantization"] = g["quantization"].arrays()
        return {k: (np.abs(s), b) for k, (s, b) in out.items()}


def _range_json(rng):
    """A depth range conf value for JSON: [min, max] in metres, or as it is (a non-numeric setting)."""
    try:
        return [float(rng[0]), float(rng[1])]
    except (TypeError, ValueError, IndexError):
        return rng if rng is None or isinstance(rng, (str, int, float)) else str(rng)


def _share(part, whole) -> float | None:
    return float(part / whole) if whole else None


def plot_cdfs(rows: list[tuple[str, dict, list[str]]], path) -> None:
    """One row per dataset (name, DepthQuality.curves(), band labels), one column per curve set: CDF of
    |relative error| per distance band (solid), quantization alone over all bands (grey, dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [k for k in rows[0][1] if not k.endswith("/quantization")]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(4.2 * len(cols), 3.0 * len(rows)), squeeze=False)
    x = np.geomspace(1e-4, 1.0, 200)
    for r, (name, curves, labels) in enumerate(rows):
        for c, key in enumerate(cols):
            ax = axes[r, c]
            err, band = curves[key]
            colours = plt.cm.viridis(np.linspace(0, 0.9, len(labels)))
            for k, lab in enumerate(labels):
                e = np.sort(err[band == k])
                if len(e):
                    ax.plot(x, np.searchsorted(e, x, side="right") / len(e), color=colours[k],
                            label=f"{lab} ({len(e)})")
            q = curves.get(f"{key}/quantization")
            if q is not None and len(q[0]):
                e = np.sort(q[0])
                ax.plot(x, np.searchsorted(e, x, side="right") / len(e), "--", color="0.5", label="8-bit quantization")
            ax.set_xscale("log")
            ax.set_ylim(0, 1)
            ax.grid(alpha=0.3)
            ax.set_title(f"{name}: {key}", fontsize=9)
            if r == len(rows) - 1:
                ax.set_xlabel("|relative depth error|")
            if c == 0:
                ax.set_ylabel("share")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def covisibility_check(frames, refs: dict[int, np.ndarray], conf: dict, ranges: dict[str, tuple[float, float]],
                       step: int = 16) -> dict:
    """Covisible views chosen with each depth range in `ranges` (covisibility.depth_range), judged at the true
    scene points (reference depth every `step` pixels of each target in `refs`, occlusion ignored): views per
    image, median overlap and parallax there, share of views under the selection's own minimum parallax,
    and how many of the selected views the ranges share (Jaccard to the first range)."""
    from imloc.core.geometry import camera_center
    from imloc.maps.depth.covisibility import covisible_images
    from imloc.maps.depth.covisibility import default_conf as covis_defaults

    conf = {**covis_defaults, **conf}
    cams, poses = [f.camera for f in frames], [(f.R, f.t) for f in frames]
    centers = np.array([camera_center(np.asarray(R, np.float64), np.asarray(t, np.float64)) for R, t in poses])
    points = {}
    for i, ref in refs.items():  # world points of the true surface seen by target i
        ys, xs = np.mgrid[step // 2 : ref.shape[0] : step, step // 2 : ref.shape[1] : step]
        z = ref[ys, xs].ravel().astype(np.float64)
        ok = z > 0
        cam = (cams[i].unproject(np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)) * z[:, None])[ok]
        R, t = np.asarray(poses[i][0], np.float64), np.asarray(poses[i][1], np.float64)
        points[i] = (cam - t) @ R
    out, first = {}, None
    for name, rng in ranges.items():
        sets = covisible_images(cams, poses, {**conf, "depth_range": rng}, targets=list(refs))
        overlap, parallax = [], []
        for i, views in sets.items():
            X = points[i]
            ri = X - centers[i]
            ri /= np.linalg.norm(ri, axis=1, keepdims=True) + 1e-300
            for j in views:
                R, t = np.asarray(poses[j][0], np.float64), np.asarray(poses[j][1], np.float64)
                x = X @ R.T + t
                z = np.maximum(x[:, 2], 1e-12)
                K = cams[j].K
                u, v = K[0, 0] * x[:, 0] / z + K[0, 2], K[1, 1] * x[:, 1] / z + K[1, 2]
                vis = (x[:, 2] > 0) & (u >= -0.5) & (v >= -0.5)
                vis &= (u <= cams[j].width - 0.5) & (v <= cams[j].height - 0.5)
                overlap.append(vis.mean() if len(vis) else 0.0)
                rj = X[vis] - centers[j]
                rj /= np.linalg.norm(rj, axis=1, keepdims=True) + 1e-300
                cos = np.clip(np.einsum("ij,ij->i", ri[vis], rj), -1, 1)
                parallax.append(float(np.degrees(np.median(np.arccos(cos)))) if vis.any() else 0.0)
        row = {"depth_range_m": _range_json(rng),
               "views_per_image": float(np.mean([len(v) for v in sets.values()])) if sets else 0.0,
               "images_without_views": int(sum(not v for v in sets.values())),
               "true_overlap_median": float(np.median(overlap)) if overlap else None,
               "true_parallax_deg_median": float(np.median(parallax)) if parallax else None,
               "share_under_min_parallax": float(np.mean(np.array(parallax) < conf["min_parallax_deg"]))
               if parallax else None}
        if first is None:
            first = sets
        else:
            jac = [len(set(sets[i]) & set(first[i])) / max(len(set(sets[i]) | set(first[i])), 1) for i in sets]
            row["jaccard_to_first"] = float(np.mean(jac)) if jac else None
        out[name] = row
    return out


def _stored(depth: np.ndarray) -> np.ndarray:
    """`depth` after the map's 8-bit log codes over its own range (`codecs.stored_depth_range`, as the builder)."""
    r = codecs.stored_depth_range(depth, "image")
    return dequantize_depth(codecs.quantize_depth(depth, 8, r), 8, r)
