"""Damped-least-squares inverse kinematics on the bimanual MuJoCo model, shared by the scripted experts and the
pose-stream teleoperator (one arm at a time; the other arm's joints stay as they are in ``data``)."""

from __future__ import annotations

import numpy as np

from lerobot_saivla.robot.model import ARM_JOINTS, HOME_ARM_QPOS, JOINT_LOWER, JOINT_UPPER


def rotation_error(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle vector (3,) that turns rotation matrix ``current`` into ``goal`` (MuJoCo's quaternion
    maths, which stays well defined near 180°)."""
    import mujoco

    quat, error = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (goal @ current.T).flatten())
    mujoco.mju_quat2Vel(error, quat, 1.0)
    return error


class ArmIK:
    """Position + orientation IK of one arm's grasp-centre site ``<arm>/tcp``.

    Args:
        model: the compiled bimanual model (`compile_bimanual_model`).
        data: an `MjData` of it used as scratch space (its other joints give the rest of the configuration).
        arm: "left" or "right".
    """

    def __init__(self, model, data, arm: str) -> None:
        import mujoco

        self._mujoco, self.model, self.data = mujoco, model, data
        self.qpos_adr = np.array([model.joint(f"{arm}/{j}").qposadr[0] for j in ARM_JOINTS])
        self.dofs = np.array([model.joint(f"{arm}/{j}").dofadr[0] for j in ARM_JOINTS])
        self.site = model.site(f"{arm}/tcp").id

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grasp-centre position (3,) and rotation (3, 3) with the arm at joint angles ``q`` (7,)."""
        self.data.qpos[self.qpos_adr] = q
        self._mujoco.mj_kinematics(self.model, self.data)
        self._mujoco.mj_comPos(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(
        self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray, iterations: int = 8, damping: float = 1e-4
    ) -> np.ndarray:
        """Joint angles (7,) near ``q`` that put the site at ``position`` with ``rotation``: damped least squares
        on the 6-D error with a null-space pull towards the home posture, clipped to the joint limits."""
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        home = np.array(HOME_ARM_QPOS)
        q = np.asarray(q, dtype=np.float64).copy()
        for _ in range(iterations):
            tcp, current = self.forward(q)
            error = np.concatenate([position - tcp, rotation_error(rotation, current)])  # (6,)
            if np.linalg.norm(error[:3]) < 1e-4 and np.linalg.norm(error[3:]) < 1e-3:
                break
            self._mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self.site)
            jac = np.vstack([jacp[:, self.dofs], jacr[:, self.dofs]])  # (6, 7)
            damped = jac.T @ np.linalg.inv(jac @ jac.T + damping * np.eye(6))  # (7, 6)
            null = np.eye(7) - damped @ jac
            q = np.clip(q + damped @ error + null @ (0.05 * (home - q)), JOINT_LOWER, JOINT_UPPER)
        return q
