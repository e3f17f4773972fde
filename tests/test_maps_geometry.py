"""Camera projection, unprojection (the pinhole part; pixel centres at integers) and point undistortion, tested
once here."""

import numpy as np
import pytest
from imloc.core.geometry import Camera, project_points, unproject_pixels

CAMERAS = [
    Camera("PINHOLE", 640, 480, (525.0, 520.0, 319.5, 239.5)),
    Camera("SIMPLE_PINHOLE", 100, 80, (90.0, 48.0, 41.0)),
    Camera("OPENCV", 320, 240, (250.0, 251.0, 160.2, 119.1, -0.2, 0.05, 0.001, 0.0)),  # distortion ignored
]


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: c.model)
def test_unproject_project_round_trip(camera):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 1, (200, 2)) * [camera.width, camera.height]
    rays = camera.unproject(xy)
    assert rays.shape == (200, 3) and (rays[:, 2] == 1).all()
    z = rng.uniform(0.1, 50, 200)
    np.testing.assert_allclose(camera.project(rays * z[:, None]), xy, rtol=0, atol=1e-9)
    X = rng.normal(size=(50, 3)) + [0, 0, 5]
    np.testing.assert_allclose(camera.unproject(camera.project(X)) * X[:, 2:], X, rtol=0, atol=1e-9)


def test_principal_point_and_focal_length():
    cam = CAMERAS[0]
    K = cam.K
    np.testing.assert_array_equal(cam.unproject(np.array([[319.5, 239.5], [844.5, 759.5]])),
                                  [[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(cam.project(np.array([[0.0, 0.0, 2.0], [2.0, -2.0, 2.0]])),
                                  [[319.5, 239.5], [844.5, -280.5]])
    xy = np.array([[3.0, 4.0]])  # the K-matrix forms are the same formula
    np.testing.assert_array_equal(unproject_pixels(xy, K), cam.unproject(xy))
    np.testing.assert_array_equal(project_points(np.array([[1.0, 2.0, 3.0]]), K),
                                  cam.project(np.array([[1.0, 2.0, 3.0]])))


def test_without_distortion_keeps_size_focal_and_principal_point():
    cam = CAMERAS[2]
    pin = cam.without_distortion()
    assert pin.model == "PINHOLE" and (pin.width, pin.height) == (cam.width, cam.height) and not pin.has_distortion
    np.testing.assert_array_equal(pin.K, cam.K)
    assert cam.has_distortion and cam.distortion == (-0.2, 0.05, 0.001, 0.0)


def test_undistort_points():
    cam = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 319.5, 239.5, -0.1))
    xy = np.array([[319.5, 239.5], [600.0, 400.0]])
    und = cam.undistort_points(xy)
    assert und.dtype == np.float64 and und.shape == (2, 2) and np.allclose(und[0], xy[0])
    # re-distorting the undistorted point gives the original
    c = np.array([319.5, 239.5])
    x = (und[1] - c) / 500.0
    np.testing.assert_allclose(x * (1 - 0.1 * (x**2).sum()) * 500.0 + c, xy[1], atol=1e-3)
    np.testing.assert_array_equal(cam.dist_coeffs, [-0.1, 0.0, 0.0, 0.0])
    pin = cam.without_distortion()
    np.testing.assert_array_equal(pin.undistort_points(xy), xy)  # a pinhole camera: unchanged
