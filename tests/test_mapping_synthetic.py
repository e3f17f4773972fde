"""Depth from RGB alone on the synthetic room (exact depth): accuracy, completeness, resume, degenerate
inputs, and the `imloc pack --depth triangulate` hook end to end. Uses the real XFeat graph (models_dir)."""

import warnings

import cv2
import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, rotmat_to_qvec
from imloc.maps.depth import config as config_mod
from imloc.maps.depth import estimate_depths, load_result, triangulated_frames
from imloc.maps.depth import estimator as estimator_mod
from imloc.maps.depth import pipeline as pipeline_mod
from imloc.maps.readers.base import Frame
from imloc.tools import synthetic

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 319.5, 239.5))
FRAME_IDS = list(range(0, 56, 8))  # 7 frames of a 160-frame loop, ~0.3 m and ~18 deg apart
# the fallback matcher off: these tests pin the first matcher's caching and geometry (test_mapping_fallback.py has its
# own, the resume of its matches included)
CONF = {"matcher": "xfeat+mnn", "fallback": {"matcher": None}}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """One work dir for the module (the one `imloc pack --out DIR/room.imloc` uses): matches are cached apart
    from depth results, so every test here matches each image once."""
    return tmp_path_factory.mktemp("mapping") / "room.imloc.depth-work"


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """Frames (PNG files) with exact depth of the synthetic room."""
    folder = tmp_path_factory.mktemp("room")
    scene = synthetic.build_scene(seed=0, conf={"texels_per_metre": 200})
    poses = synthetic.trajectory(160, seed=0, room_size=scene.room_size)
    frames, depths = [], []
    for k in FRAME_IDS:
        R, t = poses[k]
        rgb, depth = synthetic.render(scene, R, t, CAMERA)
        path = folder / f"frame-{k:04d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        frames.append(Frame(path.stem, path, CAMERA, R, t))
        depths.append(depth)
    return folder, frames, depths


def _errors(estimate, truth):
    both = (estimate > 0) & (truth > 0)
    return np.abs(estimate[both] - truth[both]) / truth[both], both.sum() / (truth > 0).sum()


def test_depth_accuracy_and_completeness(room, models_dir, work):
    _, frames, depths = room
    targets = [2, 4]
    files = estimate_depths(frames, models_dir, 640, CONF, work, targets, workers=2, progress=False)
    for i in targets:
        res = load_result(files[i])
        assert res["depth"].shape == (480, 640)
        rel, completeness = _errors(res["depth"], depths[i])
        kp, kd = res["keypoints"], res["keypoint_depth"]
        truth_kp = depths[i][np.rint(kp[:, 1]).astype(int), np.rint(kp[:, 0]).astype(int)]
        ok = kd > 0
        rel_kp = np.abs(kd[ok] - truth_kp[ok]) / truth_kp[ok]
        print(f"image {i}: grid median rel err {np.median(rel):.4f}, completeness {completeness:.3f}, "
              f"{ok.sum()} keypoints, keypoint median rel err {np.median(rel_kp):.4f}")
        # Bounds from the measured values with margin: keypoints 1.1-2.7 %, grid 0.8-2.0 %, completeness 0.71-0.73
        # (keypoints seen in one other view within 4 px, the sparse default; 2 agreeing views gave 1.0-1.8 %,
        # 0.8-1.4 % at completeness 0.48). The error is parallax-limited: XFeat keypoints are good to ~1 px, the
        # views 5-20 deg apart, and a one-view depth averages nothing.
        assert ok.sum() > 500
        assert np.median(rel_kp) < 0.035
        assert np.median(rel) < 0.026 and np.mean(rel < 0.1) > 0.9
        assert completeness > 0.6


def test_resume_does_not_recompute(room, models_dir, work, monkeypatch):
    _, frames, _ = room
    files = estimate_depths(frames, models_dir, 80, CONF, work, [3], workers=1, progress=False)
    stamp = files[3].stat().st_mtime_ns

    def fail(self, *args):
        raise AssertionError("a finished image was estimated again")

    monkeypatch.setattr(estimator_mod.DepthEstimator, "estimate", fail)
    again = estimate_depths(frames, models_dir, 80, CONF, work, [3], workers=1, progress=False)
    assert again[3] == files[3] and again[3].stat().st_mtime_ns == stamp
    with pytest.raises(AssertionError, match="again"):  # other settings: a different cache entry
        estimate_depths(frames, models_dir, 80, {**CONF, "min_confidence": 0.2}, work, [3], workers=1,
                        progress=False)
    monkeypatch.undo()

    def no_matching(self, *args):
        raise AssertionError("matches were computed again")

    # Other triangulation options: a new depth result from the cached matches, no new matching.
    monkeypatch.setattr(estimator_mod.DepthEstimator, "observe", no_matching)
    other = estimate_depths(frames, models_dir, 80, {**CONF, "triangulation": {"min_inliers": 5}}, work, [3],
                            workers=1, progress=False)
    assert other[3] != files[3]
    assert load_result(other[3])["stats"]["matches_cached"]


def test_degenerate_inputs_give_invalid_depth_and_a_warning(room, models_dir, work):
    _, frames, _ = room
    R = synthetic.look_rotation(np.array([0.0, 0.0, -1.0]) + 1e-3)  # looking at the floor from above the room
    lonely = Frame("zz-lonely", frames[0].image_path, CAMERA, R, -R @ np.array([0.0, 0.0, 40.0]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        files = estimate_depths(frames + [lonely], models_dir, 80, CONF, work, [7], workers=1, progress=False)
    assert any("no covisible" in str(w.message) for w in caught)
    assert (load_result(files[7])["depth"] == 0).all()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        files = estimate_depths(frames, models_dir, 80, {**CONF, "min_confidence": 1.01}, work, [1],
                                workers=1, progress=False)
    assert any("no match with confidence" in str(w.message) for w in caught)
    assert (load_result(files[1])["depth"] == 0).all()


def test_triangulated_frames_stride_and_grid(room, models_dir, work):
    from imloc.maps.builder import load_frame_depth, select_frames

    _, frames, depths = room
    out = triangulated_frames(list(reversed(frames)), models_dir, progress=False, depth_size=90, cache_dir=work,
                              conf=CONF, stride=4, workers=1)
    assert [f.name for f in out] == [f.name for f in frames]  # sorted by name, like the builder
    kept = select_frames(out, 4)
    assert [f.name for f in kept] == [frames[0].name, frames[4].name]
    d0 = load_frame_depth(kept[0])
    assert d0.shape == (68, 90) and (d0 > 0).any()  # on the stored grid, as estimated
    results = [p for p in work.glob("*/*.npz") if not p.parent.name.startswith("matches-")]
    assert sum(np.load(p)["depth"].shape == (68, 90) for p in results) == 2  # frames 0 and 4 (every 4th) up front
    with pytest.raises(InputError, match="not among those the preset keeps"):  # never estimated on demand
        load_frame_depth(out[1])


def test_pack_depth_triangulate_end_to_end(room, models_dir, work):
    from imloc.maps.codecs import resize_depth
    from imloc.runtime.mapfile.reader import open_map
    from imloc.tools.cli import main

    folder, frames, depths = room
    lines = []
    for f in frames:
        params = " ".join(f"{v:.10g}" for v in CAMERA.params)
        pose = " ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(f.R), *f.t])
        lines.append(f"mapping {f.name} {f.image_path.name} PINHOLE 640 480 {params} {pose}")
    (folder / "list.txt").write_text("\n".join(lines) + "\n")
    out = work.parent / "room.imloc"
    rc = main(["pack", str(folder / "list.txt"), "--format", "list", "--preset", "micro", "--depth", "triangulate",
               "--models", str(models_dir), "--retrieval", "none", "--out", str(out), "--quiet", "--workers", "1",
               "--keep-cache"])
    assert rc == 0
    assert work.is_dir()
    with open_map(out) as m:
        assert m.meta["created"]["depth"] == "triangulate"
        i = m.index(frames[3].name)
        est = m.depth(i)
        truth = resize_depth(depths[3], est.shape[1], est.shape[0])
        rel, completeness = _errors(est, truth)
        assert est.shape == (53, 70) or est.shape == (52, 70)
        assert completeness > 0.3 and np.median(rel) < 0.03
    _check_threshold_by_depth_source(out, models_dir)


def _check_threshold_by_depth_source(path, models_dir):
    """The Localizer's RANSAC threshold follows the map's depth source unless the config sets one."""
    import shutil

    from imloc.maps.writer import MapWriter
    from imloc.runtime.localizer import (
        DEFAULT_REPROJ_ERROR,
        FINAL_LOSS_SCALE_BY_DEPTH,
        REPROJ_ERROR_BY_DEPTH,
        Localizer,
    )
    from imloc.runtime.mapfile.reader import open_map
    from imloc.runtime.pose import RansacOptions
    from imloc.tools.cli import main

    assert main(["describe", str(path), "--models", str(models_dir)]) == 0
    assert Localizer(path, models_dir).conf["ransac"]["max_reproj_error"] == REPROJ_ERROR_BY_DEPTH["triangulate"] == 4
    assert Localizer(path, models_dir, {"ransac": {"max_reproj_error": 6.0}}).conf["ransac"]["max_reproj_error"] == 6
    # the final refinement's Cauchy scale follows it too, and the stored depth's size: this map's depth is downsized
    with open_map(path) as m:
        assert m.settings["depth_size"] < m.settings["rgb_size"]
    assert Localizer(path, models_dir).ransac_options.final_loss_scale == FINAL_LOSS_SCALE_BY_DEPTH[
        ("triangulate", False)] == 0.25
    full_size = path.with_name("full-size-depth.imloc")
    shutil.copy(path, full_size)
    writer = MapWriter.edit(full_size)
    writer.meta["settings"] = {**writer.meta["settings"], "depth_size": writer.meta["settings"]["rgb_size"]}
    writer.commit()
    assert Localizer(full_size, models_dir).ransac_options.final_loss_scale == FINAL_LOSS_SCALE_BY_DEPTH[
        ("triangulate", True)] == 0.18
    # a config that sets it keeps its own
    own = Localizer(full_size, models_dir, {"ransac": {"options": {"final_loss_scale": 0.5}}})
    assert own.ransac_options.final_loss_scale == 0.5
    for source, expected in (("sensor", 8.0), (None, DEFAULT_REPROJ_ERROR)):
        other = path.with_name(f"as-{source}.imloc")
        shutil.copy(path, other)
        writer = MapWriter.edit(other)
        writer.meta["created"] = {k: v for k, v in writer.meta["created"].items() if k != "depth"}
        if source:
            writer.meta["created"]["depth"] = source
        writer.commit()
        assert Localizer(other, models_dir).conf["ransac"]["max_reproj_error"] == expected
        assert Localizer(other, models_dir).ransac_options.final_loss_scale == RansacOptions().final_loss_scale


class _ExactMatcher:
    """Stands in for a matcher: every 7th pixel of the image, matched to where its true depth projects."""

    def __init__(self, frames, depths):
        self.frames, self.depths = frames, depths

    def extract_query(self, image):
        return {"image": image}

    def match_many(self, query, indices):
        return [self._match(query, j) for j in indices]

    def _match(self, query, j):
        from imloc.runtime.matching import Matches

        i = next(k for k, im in enumerate(self.images) if im is query["image"])
        ys, xs = np.mgrid[3:240 * 2:7, 3:320 * 2:7]
        xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        z = self.depths[i][ys.ravel(), xs.ravel()].astype(np.float64)
        cam = CAMERA.unproject(xy) * z[:, None]
        (Ri, ti), (Rj, tj) = (self.frames[i].R, self.frames[i].t), (self.frames[j].R, self.frames[j].t)
        x = ((cam - ti) @ Ri) @ Rj.T + tj
        uv = CAMERA.project(x)
        ok = (z > 0) & (x[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 639) & (uv[:, 1] > 0) & (uv[:, 1] < 479)
        return Matches(xy[ok].astype(np.float32), uv[ok].astype(np.float32), np.ones(int(ok.sum()), np.float32))


def test_exact_matches_give_exact_depth(room):
    """Pipeline geometry (rays, bearings, relative poses, grid placement) without a learned matcher."""
    from imloc.maps.depth.covisibility import covisible_images

    _, frames, depths = room
    est = object.__new__(estimator_mod.DepthEstimator)
    est.frames, est.conf, est.depth_size = frames, config_mod.merge(CONF), 640
    images = [f.load_image() for f in frames]
    est.matcher = _ExactMatcher(frames, depths)
    est.matcher.images = images
    frames[3].load_image = lambda: images[3]  # the same array the fake matcher recognises
    try:
        cov = covisible_images([f.camera for f in frames], [(f.R, f.t) for f in frames], targets=[3])[3]
        res = est.estimate(3, cov)
    finally:
        del frames[3].load_image
    kp, kd = res["keypoints"], res["keypoint_depth"]
    truth = depths[3][np.rint(kp[:, 1]).astype(int), np.rint(kp[:, 0]).astype(int)]
    ok = kd > 0
    assert ok.mean() > 0.5
    np.testing.assert_allclose(kd[ok], truth[ok], rtol=2e-4)  # float32 pixel positions
    rel, completeness = _errors(res["depth"], depths[3])
    assert np.median(rel) < 1e-3 and completeness > 0.5


def test_scene_depth_range_probes_where_the_poses_do_not_converge(room, models_dir, work):
    """The room's cameras look out at the walls, so no two axes converge: the range comes from a probe triangulation
    and brackets the true depths (the old fixed 0.5-8 m was only right for rooms in metres)."""
    from imloc.core.geometry import scene_depth_from_poses

    _, frames, depths = room
    assert scene_depth_from_poses(np.array([f.R for f in frames]), np.array([f.t for f in frames])) is None
    near, far = pipeline_mod.scene_depth_range(frames, models_dir, config_mod.merge(CONF), 80, work, 1, False)
    true = np.median(np.concatenate([d[d > 0] for d in depths]))
    assert far / near == pytest.approx(16.0) and np.sqrt(near * far) == pytest.approx(true, rel=0.25)
