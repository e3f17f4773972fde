"""CUDA provider parity: the same graphs on the GPU give the CPU's keypoints, descriptors and poses.

Marked `gpu`: collected only where onnxruntime has the CUDA provider (onnxruntime-gpu and a GPU); elsewhere the
run's summary says how many were left out (tests/conftest.py). `.ci/gpu` runs them on a GPU machine.
"""

import numpy as np
import pytest

pytestmark = pytest.mark.gpu


@pytest.fixture(scope="module")
def scene(tmp_path_factory, default_models):
    """(room dataset, its micro map, the default models): the synthetic room packed with the default models only."""
    from imloc.maps.readers import read_dataset
    from imloc.tools.cli import main
    from imloc.tools.synthetic import make_synthetic_scene

    work = tmp_path_factory.mktemp("cuda-room")
    listing = make_synthetic_scene(work / "scene", seed=0, num_frames=32, size=(320, 240), progress=False)
    out = work / "room-micro.imloc"
    assert main(["pack", str(listing), "--format", "list", "--preset", "micro", "--models", str(default_models),
                 "--out", str(out), "--quiet"]) == 0
    return read_dataset(listing, "list"), out, default_models


def _frames(dataset, n=3):
    return [f.load_image() for f in dataset.queries[:n]]


def test_extractor_cuda_matches_cpu(scene):
    from imloc.runtime.images import to_tensor
    from imloc.runtime.models import load_model

    cpu = load_model(scene[2], "xfeat", device="cpu")
    gpu = load_model(scene[2], "xfeat", device="cuda")
    assert "CUDAExecutionProvider" in gpu.session.get_providers()
    for image in _frames(scene[0]):
        a, b = cpu(image=to_tensor(image)), gpu(image=to_tensor(image))
        ka, kb = a["keypoints"][0][a["scores"][0] > 0], b["keypoints"][0][b["scores"][0] > 0]
        # top-k order may swap near-equal scores: compare as sets, each CPU keypoint within 0.01 px of a GPU one
        d = np.linalg.norm(ka[:, None] - kb[None], axis=2).min(1)
        assert np.mean(d < 0.01) > 0.98, f"{np.mean(d < 0.01):.3f} of CPU keypoints found on the GPU"
        same = np.linalg.norm(a["keypoints"][0] - b["keypoints"][0], axis=1) < 1e-3
        cos = np.sum(a["descriptors"][0][same] * b["descriptors"][0][same], axis=1)
        assert np.median(cos) > 0.9999


def test_retrieval_cuda_matches_cpu(scene):
    from imloc.runtime.retrieval import Retriever

    cpu, gpu = Retriever(scene[2], providers="cpu"), Retriever(scene[2], providers="cuda")
    for image in _frames(scene[0]):
        assert float(cpu.describe(image) @ gpu.describe(image)) > 0.9999


def test_localizer_cuda_poses_match_cpu(scene):
    from imloc.core.geometry import pose_errors
    from imloc.runtime.localizer import Localizer

    cpu = Localizer(scene[1], scene[2], {"device": "cpu"})
    gpu = Localizer(scene[1], scene[2], {"device": "cuda"})
    localized = agree = 0
    for q in scene[0].queries:
        a, b = cpu.localize(q.load_image(), q.camera), gpu.localize(q.load_image(), q.camera)
        assert a.status == b.status
        if a.success:
            localized += 1
            dt, dr = pose_errors(a.R, a.t, b.R, b.t)
            agree += dt < 1e-3 and dr < 0.05
    assert localized and agree >= localized - 1  # one query may flip a RANSAC draw on a changed match
