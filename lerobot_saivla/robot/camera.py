"""Cameras of the bimanual robot: pinhole calibration (OpenCV convention), projection of world points, and where
each hand appears in a camera (the geometry behind the wrist ROIs of paper §ROI and the sim's occlusion probe).

Part of the robot description: the policy's ROI step and the sim both use it; it needs only the calibration
(K, R, t) and `observation.state` (through `lerobot_saivla.robot.kinematics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_saivla.robot.kinematics import forward_kinematics
from lerobot_saivla.robot.model import ACTION_DIM, ARMS, EE_ACTION_DIM, EE_POSITION_SLICES


def camera_calibration_from_model(model, data, camera: str, height: int, width: int) -> dict[str, object]:
    """Exact pinhole calibration of a MuJoCo camera for an (height, width) image, OpenCV convention.

    K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] with f = (H / 2) / tan(fovy / 2), cx = W / 2, cy = H / 2 (pixel
    centres at half-integers: pixel (u, v) covers [u, u + 1) x [v, v + 1)). Extrinsics map world to camera:
    x_cam = R x_world + t, with the camera's z forward, x right and y down in the image; no distortion.
    """
    cam = model.camera(camera)
    fovy = math.radians(float(cam.fovy[0]))
    focal = (height / 2.0) / math.tan(fovy / 2.0)
    intrinsics = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    # MuJoCo cameras look along -z with +y up; OpenCV looks along +z with +y down: flip y and z.
    cam_to_world = data.cam_xmat[cam.id].reshape(3, 3)  # columns: camera axes in world
    rotation = np.diag([1.0, -1.0, -1.0]) @ cam_to_world.T
    translation = -rotation @ data.cam_xpos[cam.id]
    return {"K": intrinsics, "R": rotation, "t": translation, "width": width, "height": height, "convention": "opencv"}


def project_points(points: np.ndarray, calibration: dict) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) → pixel coordinates (N, 2) (u right, v down) and depth (N,) along the optical axis.

    OpenCV's camera model (`cv2.projectPoints`): K, R, t and, when the calibration has them (a real camera
    calibrated with `cv2.calibrateCamera`), its distortion coefficients ``dist`` (k1, k2, p1, p2[, k3, ...]);
    the sim's cameras are ideal pinholes (no ``dist``)."""
    import cv2

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rotation = np.asarray(calibration["R"], dtype=np.float64)
    translation = np.asarray(calibration["t"], dtype=np.float64).reshape(3)
    depth = points @ rotation[2] + translation[2]
    if len(points) == 0:
        return np.zeros((0, 2)), depth
    distortion = np.zeros(5) if calibration.get("dist") is None else np.asarray(calibration["dist"], dtype=np.float64)
    rotation_vector, _ = cv2.Rodrigues(rotation)
    uv, _ = cv2.projectPoints(
        points[:, None], rotation_vector, translation, np.asarray(calibration["K"], dtype=np.float64), distortion
    )
    return uv.reshape(-1, 2), depth


HAND_RADIUS_M = 0.09  # m: the sphere around the grasp centre that a wrist ROI must contain (fingers + palm)
MIN_DEPTH_M = 0.05  # m: closer than this to the camera (or behind it) is not a valid projection


@dataclass
class ROIGeometry:
    """Boxes and the per-ROI geometric quantities the confidence is made of."""

    boxes: np.ndarray  # (B, 2, 4) u, v, half width, half height (px)
    depth: np.ndarray  # (B, 2) m along the optical axis
    in_frame: np.ndarray  # (B, 2) fraction of the box area inside the image, 0..1
    depth_valid: np.ndarray  # (B, 2) bool


def hand_positions(states: np.ndarray) -> dict[str, np.ndarray]:
    """{arm: (B, 3) grasp-centre positions} of states (B, 16) joint states (forward kinematics) or (B, 14)
    end-effector states (their positions, `EE_STATE_NAMES`)."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    if states.shape[-1] == EE_ACTION_DIM:
        return {arm: states[:, EE_POSITION_SLICES[arm]] for arm in ARMS}
    if states.shape[-1] != ACTION_DIM:
        raise ValueError(
            f"Hand positions come from the bimanual robot's joint state ({ACTION_DIM}) or end-effector state "
            f"({EE_ACTION_DIM}); got states of shape {states.shape}."
        )
    poses = forward_kinematics(states)
    return {arm: poses[arm]["position"].reshape(len(states), 3) for arm in ARMS}


def roi_geometry(
    states: np.ndarray, calibration: dict, hand_radius: float = HAND_RADIUS_M, min_half_size: float = 4.0
) -> ROIGeometry:
    """Project both grasp centres of ``states`` (`hand_positions`: joint or end-effector states) into the camera of
    ``calibration`` (K, R, t, width, height).

    The half size of each square box is the projected hand radius f · r / depth (so it shrinks as the hand
    moves away), at least ``min_half_size`` pixels."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    positions = hand_positions(states)
    focal = float(np.asarray(calibration["K"])[0, 0])
    width, height = int(calibration["width"]), int(calibration["height"])
    batch = states.shape[0]
    boxes = np.zeros((batch, len(ARMS), 4))
    depth = np.zeros((batch, len(ARMS)))
    for index, arm in enumerate(ARMS):
        uv, z = project_points(positions[arm], calibration)
        depth[:, index] = z
        valid = z > MIN_DEPTH_M
        half = np.where(valid, focal * hand_radius / np.maximum(z, MIN_DEPTH_M), 0.0)
        half = np.maximum(half, min_half_size)
        boxes[:, index] = np.stack([np.where(valid, uv[:, 0], -1e6), np.where(valid, uv[:, 1], -1e6), half, half], 1)
    u0, u1 = boxes[..., 0] - boxes[..., 2], boxes[..., 0] + boxes[..., 2]
    v0, v1 = boxes[..., 1] - boxes[..., 3], boxes[..., 1] + boxes[..., 3]
    inside_u = np.clip(np.minimum(u1, width) - np.maximum(u0, 0.0), 0.0, None)
    inside_v = np.clip(np.minimum(v1, height) - np.maximum(v0, 0.0), 0.0, None)
    in_frame = inside_u * inside_v / np.maximum((u1 - u0) * (v1 - v0), 1e-9)
    depth_valid = depth > MIN_DEPTH_M
    return ROIGeometry(boxes=boxes, depth=depth, in_frame=np.where(depth_valid, in_frame, 0.0), depth_valid=depth_valid)


def occlusion_free(
    depth_buffer: np.ndarray, geometry: ROIGeometry, margin: float = 0.03, own: np.ndarray | None = None
) -> np.ndarray:
    """(B, 2) fraction of 3×3 probe pixels around each projected grasp centre where the rendered depth is not in
    front of the hand by more than ``margin`` m (1 = unoccluded). depth_buffer: (B, H, W) metres along the axis;
    own: optional (B, 2, H, W) bool, pixels that show that hand itself (a segmentation buffer), never occluding."""
    batch, height, width = depth_buffer.shape
    result = np.zeros(geometry.depth.shape)
    offsets = np.array([-1, 0, 1]) * 0.25
    for b in range(batch):
        for r in range(geometry.depth.shape[1]):
            if not geometry.depth_valid[b, r]:
                continue
            u, v, half, _ = geometry.boxes[b, r]
            hits, total = 0, 0
            for du in offsets:
                for dv in offsets:
                    col, row = int(u + du * half), int(v + dv * half)
                    if 0 <= col < width and 0 <= row < height:
                        total += 1
                        itself = own is not None and own[b, r, row, col]
                        hits += bool(itself or depth_buffer[b, row, col] >= geometry.depth[b, r] - margin)
            result[b, r] = hits / total if total else 0.0
    return result


def roi_confidence(geometry: ROIGeometry, calibrated: bool = True, unoccluded: np.ndarray | None = None) -> np.ndarray:
    """(B, 2) confidence in [0, 1]: in-frame fraction × depth validity × (unoccluded fraction when a depth buffer
    is available) × calibration presence."""
    confidence = geometry.in_frame * geometry.depth_valid
    if unoccluded is not None:
        confidence = confidence * unoccluded
    return confidence * float(calibrated)
