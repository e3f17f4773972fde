"""Query image loading and validation: every bad input is a one-line InputError."""

import cv2
import numpy as np
import pytest
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.runtime.images import check_camera, check_image, read_image, resize_with_camera, to_rgb8


def test_read_color_gray_and_16bit(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    assert np.array_equal(read_image(tmp_path / "c.png"), rgb)
    cv2.imwrite(str(tmp_path / "g.png"), rgb[..., 0])
    g = read_image(tmp_path / "g.png")
    assert g.shape == (40, 60, 3) and np.array_equal(g[..., 2], rgb[..., 0])
    cv2.imwrite(str(tmp_path / "w.png"), rgb[..., ::-1].astype(np.uint16) * 257)
    assert np.array_equal(read_image(tmp_path / "w.png"), rgb)


@pytest.mark.parametrize("content, match", [(b"", "empty"), (b"not an image at all", "cannot decode")])
def test_unreadable_files(tmp_path, content, match):
    (tmp_path / "bad.jpg").write_bytes(content)
    with pytest.raises(InputError, match=match):
        read_image(tmp_path / "bad.jpg")


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "nope.jpg")


def test_enormous_image_refused_from_header(tmp_path):
    cv2.imwrite(str(tmp_path / "big.png"), np.zeros((3000, 3000), np.uint8))  # compresses to a few KB
    with pytest.raises(InputError, match="MP"):
        read_image(tmp_path / "big.png", max_pixels=4_000_000)


def test_tiny_float_and_odd_layouts_refused():
    with pytest.raises(InputError, match="too small"):
        check_image(np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(InputError, match="uint8 or uint16"):
        to_rgb8(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(InputError, match="shape"):
        to_rgb8(np.zeros((32, 32, 2), np.uint8))
    with pytest.raises(InputError, match="empty"):
        to_rgb8(np.zeros((0, 32, 3), np.uint8))
    assert to_rgb8(np.zeros((32, 32, 4), np.uint8)).shape == (32, 32, 3)


def test_camera_must_match_image_size():
    cam = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))
    check_camera(cam, np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(InputError, match="640x480 but the image is 320x240"):
        check_camera(cam, np.zeros((240, 320, 3), np.uint8))


@pytest.mark.parametrize(
    "params", [(np.nan, 525.0, 320.0, 240.0), (0.0, 525.0, 320.0, 240.0), (525.0, 525.0, 3200.0, 240.0)]
)
def test_bad_intrinsics(params):
    with pytest.raises(InputError):
        Camera("PINHOLE", 640, 480, params)


def test_resize_large_query_scales_camera():
    cam = Camera("PINHOLE", 4000, 3000, (3000.0, 3000.0, 1999.5, 1499.5))
    small, scam = resize_with_camera(np.zeros((3000, 4000, 3), np.uint8), cam, 1000, 750)
    assert small.shape == (750, 1000, 3) and (scam.width, scam.height) == (1000, 750)
    assert scam.K[0, 0] == pytest.approx(750.0) and scam.K[0, 2] == pytest.approx(499.5)
