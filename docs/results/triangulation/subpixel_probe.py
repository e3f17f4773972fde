"""Lab probe: would sub-pixel keypoints help? XFeat's keypoints are integer pixels of its heatmap; a 1-D quadratic fit
through the 3 heatmap values around each peak (per axis, clipped to half a pixel) moves them to sub-pixel positions.
Measured: the distance of mutual-NN matches between neighbouring map images from their epipolar lines (exact poses),
integer against refined keypoints. argv: DATA FORMAT GAP (GAP: frames apart in the mapping list; the first 24).
"""

import sys

import numpy as np
import torch
from imloc.export.models.xfeat import XFeat
from imloc.maps.readers import read_dataset

torch.set_grad_enabled(False)
model = XFeat().eval()


def detect(img: np.ndarray):
    """Integer keypoints, refined keypoints, descriptors of an image cropped to multiples of 32."""
    h, w = img.shape[0] // 32 * 32, img.shape[1] // 32 * 32
    x = torch.from_numpy(np.ascontiguousarray(img[:h, :w])).permute(2, 0, 1)[None].float() / 255
    kpts, scores, desc = model(x)
    heat = model.heatmap(model.net(x)[1])[0, 0].numpy()
    keep = scores[0].numpy() > 0
    k, d = kpts[0].numpy()[keep], desc[0].numpy()[keep]
    xi, yi = k[:, 0].astype(int), k[:, 1].astype(int)
    inside = (xi > 0) & (yi > 0) & (xi < w - 1) & (yi < h - 1)
    xi, yi = xi[inside], yi[inside]
    refined = k.copy()
    centre = heat[yi, xi]
    for axis, (dx, dy) in enumerate(((1, 0), (0, 1))):
        before, after = heat[yi - dy, xi - dx], heat[yi + dy, xi + dx]
        curvature = before + after - 2 * centre
        peak = curvature < 0  # a maximum along this axis: the parabola's vertex
        offset = np.where(peak, 0.5 * (before - after) / np.where(peak, curvature, -1.0), 0.0)
        refined[inside, axis] += np.clip(offset, -0.5, 0.5)
    return k, refined, d


def mutual_nn(d0: np.ndarray, d1: np.ndarray, min_cossim: float = 0.82):
    sim = d0 @ d1.T
    i, j = sim.argmax(1), sim.argmax(0)
    keep = (j[i] == np.arange(len(i))) & (sim[np.arange(len(i)), i] > min_cossim)
    return np.nonzero(keep)[0], i[keep]


def epipolar_px(x0: np.ndarray, x1: np.ndarray, f0, f1) -> np.ndarray:
    """Distance (px) of x1 from the epipolar lines of x0, from the frames' exact poses and intrinsics."""
    R = f1.R @ f0.R.T
    t = f1.t - R @ f0.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    fundamental = np.linalg.inv(f1.camera.K).T @ tx @ R @ np.linalg.inv(f0.camera.K)
    lines = np.c_[x0, np.ones(len(x0))] @ fundamental.T
    return np.abs((lines * np.c_[x1, np.ones(len(x1))]).sum(1)) / np.linalg.norm(lines[:, :2], axis=1)


path, fmt, gap = sys.argv[1], sys.argv[2], int(sys.argv[3])
frames = list(read_dataset(path, fmt, None).mapping)[:24]
dist = {"integer": [], "refined": []}
for a in range(0, len(frames) - gap, 2):
    f0, f1 = frames[a], frames[a + gap]
    (k0, r0, d0), (k1, r1, d1) = detect(f0.load_image()), detect(f1.load_image())
    i, j = mutual_nn(d0, d1)
    dist["integer"].append(epipolar_px(k0[i], k1[j], f0, f1))
    dist["refined"].append(epipolar_px(r0[i], r1[j], f0, f1))
for key, v in dist.items():
    v = np.concatenate(v)
    near = v[v < 2]
    print(f"{path} {key}: {len(v)} matches, within 2 px: median {np.median(near):.3f} mean {near.mean():.3f}; "
          f"below 0.5 px {(v < 0.5).mean():.3f}")
