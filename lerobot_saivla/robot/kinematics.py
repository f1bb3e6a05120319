"""Forward kinematics of the bimanual robot from `observation.state`, as one would use a URDF on a real robot.

Works on live observations and on recorded datasets alike: only the 16-D state is needed (joint angles in rad,
hand openings in m). The robot model is identified by `ROBOT_MODEL_ID` (stored in dataset meta by the recorder),
so the ROI projection can pick the matching kinematics.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from lerobot_saivla.robot.model import (
    ACTION_DIM,
    ARMS,
    EE_ACTION_DIM,
    EE_HAND_INDEX,
    EE_POSITION_SLICES,
    EE_ROTATION_SLICES,
    HAND_INDEX,
    HOME_STATE,
    BimanualIndex,
    compile_bimanual_model,
)

ROBOT_MODEL_ID = "saivla_bimanual_panda/v1"


class BimanualKinematics:
    """End-effector (grasp centre, site ``<arm>/tcp``) poses of both arms for a batch of states."""

    def __init__(self) -> None:
        import mujoco

        self._mujoco = mujoco
        self.model = compile_bimanual_model((), wrist_cameras=False, with_pot=False)
        self.data = mujoco.MjData(self.model)
        self.index = BimanualIndex(self.model)
        self._hand_bodies = {arm: self.model.body(f"{arm}/hand").id for arm in ARMS}

    def end_effector_poses(self, state: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """state (16,) or (N, 16) → {arm: {"position": (N, 3) m, "rotation": (N, 3, 3), "opening": (N,) m}}."""
        states = np.asarray(state, dtype=np.float64)
        single = states.ndim == 1
        states = np.atleast_2d(states)
        if states.shape[-1] != ACTION_DIM or states.ndim != 2:
            raise ValueError(
                f"Expected observation.state of shape ({ACTION_DIM},) or (N, {ACTION_DIM}) (per arm 7 joints + 1 "
                f"hand, left first); got {np.asarray(state).shape}."
            )
        if not np.all(np.isfinite(states)):
            raise ValueError("observation.state contains NaN/inf; forward kinematics needs finite joint angles.")
        poses = {arm: {"position": [], "rotation": [], "opening": []} for arm in ARMS}
        for row in states:
            self.data.qpos[self.index.arm_qpos] = row
            self._mujoco.mj_kinematics(self.model, self.data)
            for arm in ARMS:
                site = self.index.tcp_sites[arm]
                poses[arm]["position"].append(self.data.site_xpos[site].copy())
                poses[arm]["rotation"].append(self.data.site_xmat[site].reshape(3, 3).copy())
                poses[arm]["opening"].append(row[HAND_INDEX[arm]])
        result = {arm: {key: np.array(values) for key, values in pose.items()} for arm, pose in poses.items()}
        if single:
            result = {arm: {key: value[0] for key, value in pose.items()} for arm, pose in result.items()}
        return result


@lru_cache(maxsize=1)
def _default_kinematics() -> BimanualKinematics:
    return BimanualKinematics()


def forward_kinematics(state: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """`BimanualKinematics.end_effector_poses` on a shared model (built on first use)."""
    return _default_kinematics().end_effector_poses(state)


# Orientations as rotation vectors relative to the home orientation (the end-effector action mode).


def rotation_matrix(vector: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (…, 3) (axis × angle, rad) → rotation matrix (…, 3, 3)."""
    vector = np.asarray(vector, dtype=np.float64)
    angle = np.linalg.norm(vector, axis=-1)[..., None, None]  # (…, 1, 1)
    x, y, z = np.moveaxis(vector, -1, 0)
    zero = np.zeros_like(x)
    skew = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    small = angle < 1e-8  # sin(a)/a → 1, (1 - cos a)/a² → 1/2
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * skew + b * skew @ skew


def quaternion_yaw(quaternion) -> float:
    """Yaw (rad, about the world z axis) of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quaternion)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rotation_vector(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrix (…, 3, 3) → rotation vector (…, 3), angle in [0, π] (the inverse of `rotation_matrix`)."""
    import mujoco

    matrices = np.asarray(matrix, dtype=np.float64).reshape(-1, 3, 3)
    vectors = np.zeros((len(matrices), 3))
    quaternion = np.zeros(4)
    for index, rotation in enumerate(matrices):
        mujoco.mju_mat2Quat(quaternion, rotation.flatten())
        if quaternion[0] < 0:  # the shorter way round: angle ≤ π
            quaternion = -quaternion
        mujoco.mju_quat2Vel(vectors[index], quaternion, 1.0)
    return vectors.reshape((*np.shape(matrix)[:-2], 3))


@lru_cache(maxsize=1)
def home_rotations() -> dict[str, np.ndarray]:
    """Per arm: the grasp centre's rotation (3, 3) at `HOME_STATE`, the zero of the end-effector orientation."""
    poses = forward_kinematics(HOME_STATE)
    return {arm: poses[arm]["rotation"] for arm in ARMS}


def end_effector_state(state: np.ndarray) -> np.ndarray:
    """16-D joint state(s) (…, 16) → the end-effector state (…, 14) (`EE_STATE_NAMES`): per arm the grasp centre's
    position (m), its rotation vector relative to the home orientation, R = exp([r]×) · R_home (world frame, rad),
    and the hand opening (m)."""
    states = np.asarray(state, dtype=np.float64)
    poses = forward_kinematics(states.reshape(-1, ACTION_DIM))
    home = home_rotations()
    result = np.zeros((len(states.reshape(-1, ACTION_DIM)), EE_ACTION_DIM))
    for arm in ARMS:
        result[:, EE_POSITION_SLICES[arm]] = poses[arm]["position"]
        relative = poses[arm]["rotation"] @ home[arm].T  # (N, 3, 3): the rotation from home, world frame
        result[:, EE_ROTATION_SLICES[arm]] = rotation_vector(relative)
        result[:, EE_HAND_INDEX[arm]] = poses[arm]["opening"]
    return result.reshape((*states.shape[:-1], EE_ACTION_DIM))


def end_effector_rotation(arm: str, vector: np.ndarray) -> np.ndarray:
    """The grasp centre's rotation (3, 3) for ``arm``'s rotation vector relative to home (`end_effector_state`)."""
    return rotation_matrix(vector) @ home_rotations()[arm]


def closing_axes(state: np.ndarray) -> np.ndarray:
    """End-effector state(s) (…, 14) → (…, 2, 3) each hand's closing axis (its grasp frame's y axis, world; `ARMS`
    order): the fingers close along it, so a grasped object sits centred on it."""
    state = np.asarray(state, dtype=np.float64)
    return np.stack([end_effector_rotation(arm, state[..., EE_ROTATION_SLICES[arm]])[..., :, 1] for arm in ARMS],
                    axis=-2)  # fmt: skip


def rotate_towards(current: np.ndarray, goal: np.ndarray, max_angle: float) -> np.ndarray:
    """Rotation (3, 3) ``current`` turned towards ``goal`` by at most ``max_angle`` rad (about their relative axis)."""
    relative = rotation_vector(goal @ current.T)  # world frame
    angle = float(np.linalg.norm(relative))
    if angle <= max_angle:
        return np.asarray(goal, dtype=np.float64)
    return rotation_matrix(relative * (max_angle / angle)) @ current
