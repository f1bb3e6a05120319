"""The camera model behind the wrist ROIs (`robot.camera.project_points`): OpenCV's, through `cv2.projectPoints`,
so the pinhole projection of the sim's cameras and the distortion of a real camera's calibration
(``cv2.calibrateCamera``'s k1, k2, p1, p2, k3) are one code path."""

import numpy as np
import pytest

from lerobot_saivla.robot.camera import project_points, roi_geometry
from lerobot_saivla.robot.model import HOME_STATE


def _rotation(seed: int) -> np.ndarray:
    """A proper rotation (det +1), as every camera extrinsic is."""
    q = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))[0]
    return q * np.sign(np.linalg.det(q))


CALIBRATION = {
    "K": [[60.0, 0.0, 32.0], [0.0, 58.0, 30.0], [0.0, 0.0, 1.0]],
    "R": _rotation(0),
    "t": [0.05, -0.02, 1.4],
    "width": 64,
    "height": 64,
}


def _by_hand(points, calibration, dist=(0.0, 0.0, 0.0, 0.0, 0.0)):
    """The Brown–Conrady model OpenCV documents, written out: normalise, distort, apply K."""
    camera = points @ np.asarray(calibration["R"]).T + calibration["t"]
    x, y = camera[:, 0] / camera[:, 2], camera[:, 1] / camera[:, 2]
    k1, k2, p1, p2, k3 = dist
    r2 = x**2 + y**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2)
    yd = y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y
    K = np.asarray(calibration["K"])
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1), camera[:, 2]


def test_pinhole_projection_and_depth():
    points = np.random.default_rng(1).uniform(-0.3, 0.3, size=(50, 3))
    uv, depth = project_points(points, CALIBRATION)
    expected_uv, expected_depth = _by_hand(points, CALIBRATION)
    np.testing.assert_allclose(uv, expected_uv, atol=1e-9)
    np.testing.assert_allclose(depth, expected_depth, atol=1e-12)
    assert project_points(np.zeros((0, 3)), CALIBRATION)[0].shape == (0, 2)


def test_a_real_cameras_distortion_is_applied():
    dist = (-0.25, 0.08, 0.001, -0.002, -0.01)
    points = np.random.default_rng(2).uniform(-0.3, 0.3, size=(50, 3))
    uv, _ = project_points(points, {**CALIBRATION, "dist": list(dist)})
    expected, _ = _by_hand(points, CALIBRATION, dist)
    np.testing.assert_allclose(uv, expected, atol=1e-6)
    pinhole, _ = project_points(points, CALIBRATION)
    assert np.abs(uv - pinhole).max() > 0.1  # barrel distortion moves off-centre points by pixels


def test_the_roi_boxes_follow_the_distorted_projection():
    state = HOME_STATE[None]
    pinhole = roi_geometry(state, CALIBRATION)
    distorted = roi_geometry(state, {**CALIBRATION, "dist": [-0.3, 0.0, 0.0, 0.0, 0.0]})
    assert pinhole.boxes.shape == distorted.boxes.shape == (1, 2, 4)
    np.testing.assert_allclose(pinhole.depth, distorted.depth)  # depth is undistorted
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(pinhole.boxes[..., :2], distorted.boxes[..., :2], atol=1e-3)
