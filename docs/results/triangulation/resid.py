"""Residuals of a map's 2D-3D matches under the ground-truth query pose, split along the map ray (depth error)
and across it (keypoint noise): the point on the map ray closest to the true query ray splits each one.

argv: DATA (an imloc.list) MAP [THRESHOLD_PX]; models from out/ba/models.
"""

import sys

import numpy as np
from imloc.core.geometry import camera_center
from imloc.maps.readers import read_dataset
from imloc.runtime.localizer import Localizer


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    pc = points @ R.T + t
    return (pc[:, :2] / pc[:, 2:]) * K[[0, 1], [0, 1]] + K[:2, 2]


def split_residuals(p2d, X, Cm, query, camera):
    """(total, along the map ray, across it) in query pixels for world points X seen from map centres Cm."""
    s = camera.unproject(p2d)
    s = (s / np.linalg.norm(s, axis=1, keepdims=True)) @ query.R  # query rays in the world
    Cq = camera_center(query.R, query.t)
    ray = X - Cm
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    b = np.einsum("ij,ij->i", ray, s)
    d, e = np.einsum("ij,ij->i", ray, Cm - Cq), np.einsum("ij,ij->i", s, Cm - Cq)
    lam = (b * e - d) / (1 - b * b)  # closest point of the map ray to the query ray
    Xc = Cm + lam[:, None] * ray
    px, pc = project(X, query.R, query.t, camera.K), project(Xc, query.R, query.t, camera.K)
    return np.linalg.norm(px - p2d, axis=1), np.linalg.norm(px - pc, axis=1), np.linalg.norm(pc - p2d, axis=1)


def main() -> None:
    data, map_path = sys.argv[1], sys.argv[2]
    thr = float(sys.argv[3]) if len(sys.argv) > 3 else 4.0
    dataset = read_dataset(data, "list")
    loc = Localizer(map_path, "out/ba/models", {"keep_correspondences": True})
    index = {n: i for i, n in enumerate(loc.names)}
    centres = {i: camera_center(loc.reader.images[i].R, loc.reader.images[i].t) for i in range(len(loc.names))}
    parts = []
    for q in dataset.queries:
        res = loc.localize(q.load_image(), q.camera)
        c = res.correspondences
        if c is None:
            continue
        owner = np.concatenate([np.full(n, index[k]) for k, n in res.correspondences_per_image.items()])
        tot, along, across = split_residuals(c["points2d"], c["points3d"], np.stack([centres[o] for o in owner]), q,
                                             c["camera"])
        inl = tot < thr
        parts.append((tot[inl], along[inl], across[inl]))
        print(f"{q.name}: {len(tot)} matches, {inl.sum()} within {thr} px, median total {np.median(tot[inl]):.2f} "
              f"along {np.nanmedian(along[inl]):.2f} across {np.nanmedian(across[inl]):.2f} px")
    tot, along, across = (np.concatenate(p) for p in zip(*parts))
    print(f"all: {len(tot)} residuals within {thr} px under the true pose, median total {np.median(tot):.3f}, "
          f"along the map rays {np.nanmedian(along):.3f}, across {np.nanmedian(across):.3f} px")


if __name__ == "__main__":
    main()
