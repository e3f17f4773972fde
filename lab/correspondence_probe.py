"""Probe: how good the 2D-3D correspondences are, against the queries' ground-truth poses, and how each estimator does
on them (RESULTS "Sparse captures", "Where mic-sparse8's gap is").

argv: DATASET FORMAT SPLIT MAP MODELS [--baseline]; SPLIT "" for none. Per query, the product's lifted
correspondences: how many, how many reproject within 4 / 8 px under the ground-truth pose, the median of those within
8 px; then the position error of the product's pose (status ok, else 1 m) and of pycolmap's LO-RANSAC + refinement
(the hloc-style baseline's estimator) on the same correspondences at 4 and 12 px. `--baseline` adds the same counts
for the hloc-style baseline's correspondences (its own map, built here). Ends with the medians.
"""

import sys

import numpy as np
from imloc.core.geometry import camera_center
from imloc.maps.readers import read_dataset
from imloc.runtime.localizer import Localizer


def gt_residuals(q, camera, xy: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Reprojection error (px) of world points `xyz` at pixels `xy` under the query's ground-truth pose."""
    cam_pts = xyz @ np.asarray(q.R).T + np.asarray(q.t)
    err = np.linalg.norm(camera.project(cam_pts) - xy, axis=1)
    err[cam_pts[:, 2] <= 0] = np.inf
    return err


def counts(err: np.ndarray) -> tuple[int, int, int, float]:
    near = err[err < 8]
    return len(err), int((err < 4).sum()), len(near), float(np.median(near)) if len(near) else float("nan")


def position_error(q, R, t) -> float:
    return 1.0 if R is None else float(np.linalg.norm(camera_center(R, t) - camera_center(q.R, q.t)))


def main(data: str, fmt: str, split: str, map_path: str, models: str, baseline: bool) -> None:
    from imloc.tools.baselines.structure import localize_2d3d

    dataset = read_dataset(data, fmt, split or None)
    loc = Localizer(map_path, models, {"keep_correspondences": True})
    base = None
    if baseline:
        from imloc.tools.baselines.localizer import BaselineLocalizer

        base = BaselineLocalizer(dataset.mapping, models, methods=("hloc",))
    rows = []
    print("query | ours: corr <4px <8px med | hloc-style: corr <4px <8px med | pose error cm: ours, pycolmap 4 / 12 px")
    for q in dataset.queries:
        res = loc.localize(q.load_image(), q.camera)
        c = res.correspondences
        ours = counts(gt_residuals(q, c["camera"], c["points2d"], c["points3d"])) if c else (0, 0, 0, np.nan)
        theirs = baseline_counts(base, q) if base is not None else (0, 0, 0, np.nan)
        errs = [position_error(q, res.R, res.t) if res.success else 1.0]
        for px in (4.0, 12.0):
            o = localize_2d3d(c["points2d"], c["points3d"], c["camera"], px) if c else {"R": None, "t": None}
            errs.append(position_error(q, o["R"], o["t"]))
        rows.append((ours, theirs, errs))
        print(f"{q.name} | {ours[0]} {ours[1]} {ours[2]} {ours[3]:.2f} | {theirs[0]} {theirs[1]} {theirs[2]} "
              f"{theirs[3]:.2f} | " + " ".join(f"{100 * e:.2f}" for e in errs))
    med = lambda k, i: float(np.nanmedian([r[k][i] for r in rows]))  # noqa: E731
    print(f"median: ours corr {med(0, 0):.0f}, <8px {med(0, 2):.0f}, residual {med(0, 3):.2f} px; "
          f"hloc-style corr {med(1, 0):.0f}, <8px {med(1, 2):.0f}, residual {med(1, 3):.2f} px; pose error cm: ours "
          f"{100 * med(2, 0):.2f}, pycolmap 4 px {100 * med(2, 1):.2f}, 12 px {100 * med(2, 2):.2f}")


def baseline_counts(base, q) -> tuple[int, int, int, float]:
    """The hloc-style baseline's correspondences of query `q` (its retrieval, matcher and point cloud) as `counts`."""
    from imloc.runtime.retrieval import retrieve
    from imloc.tools.baselines import structure
    from imloc.tools.baselines.features import match_indices

    image = q.load_image()
    idx, _ = retrieve(base.retriever.describe(image), base.map_descriptors, int(base.conf["topk"]))
    query = base.matcher.extract_query(image)
    per_image = []
    for j in idx:
        _, kp, m = match_indices(base.matcher, query, int(j), None, base.lookups[int(j)], query["max_size"])
        per_image.append((int(j), kp, m.query_xy))
    xy, xyz = structure.lift_to_points(per_image, base.cloud)
    return counts(gt_residuals(q, q.camera, xy, xyz))


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--baseline"]
    main(*args[:5], baseline="--baseline" in sys.argv[1:])
