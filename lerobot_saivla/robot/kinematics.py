"""Forward kinematics of the bimanual robot from `observation.state`, as one would use a URDF on a real robot.

Works on live observations and on recorded datasets alike: only the 16-D state is needed (joint angles in rad,
hand openings in m). The robot model is identified by `ROBOT_MODEL_ID` (stored in dataset meta by the recorder),
so the ROI projection can pick the matching kinematics.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from lerobot_saivla.robot.model import ACTION_DIM, ARMS, HAND_INDEX, BimanualIndex, compile_bimanual_model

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
