"""`imloc describe`: descriptors added to an existing map without repacking its images."""

import numpy as np
import pytest
from imloc.maps.builder import pack
from imloc.maps.presets import preset
from imloc.maps.readers import read_dataset
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.retrieval import Retriever
from imloc.tools.cli import main


@pytest.fixture(scope="module")
def real_map(tmp_path_factory, seven_scenes):
    frames = read_dataset(seven_scenes, "7scenes", "s50").mapping[:3]
    path = tmp_path_factory.mktemp("describe") / "m.imloc"
    pack(frames, path, preset("micro"), workers=1, progress=False)
    return path


def test_describe_adds_a_set_and_keeps_image_blobs(real_map, models_dir, capsys):
    with open_map(real_map) as m:
        before = [m.rgb(i).tobytes() for i in range(len(m.images))]
        assert m.descriptor_sets == []
    assert main(["describe", str(real_map), "--models", str(models_dir), "--quiet"]) == 0
    with open_map(real_map) as m:
        assert len(m.descriptor_sets) == 1
        name = m.descriptor_sets[0]
        descs = m.descriptors(name)
        assert [m.rgb(i).tobytes() for i in range(len(m.images))] == before
        retriever = Retriever(models_dir, name)
        cam = m.images[1].camera
        expected = retriever.describe(m.rgb(1), original_size=(cam.width, cam.height))
    assert descs.shape == (3, retriever.dim)
    np.testing.assert_allclose(descs[1], expected, atol=2e-3)  # stored as fp16
    assert name in capsys.readouterr().out


def test_describe_errors_are_one_line(tmp_path, models_dir, capsys):
    assert main(["describe", str(tmp_path / "missing.imloc"), "--models", str(models_dir)]) == 2
    assert "not found" in capsys.readouterr().err
