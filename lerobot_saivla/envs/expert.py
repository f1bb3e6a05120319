"""Scripted experts for the bimanual suites: pick-and-place planned in Cartesian space, damped-least-squares IK on
the env's own MuJoCo model, executed as smooth joint-space targets.

Every commanded joint moves at most `JOINT_STEP` per control step (0.9°, inside the ternary grid's δθ = 1° and
far inside Franka's velocity limits) and the hand at most `GRIPPER_STEP` (inside the tokenizer's gripper δ, 5 %
of its 4 cm range), so a SaiVLA policy can track the demonstrations on its ternary grid.

Phases: above the object → down to the grasp → close → lift → over the goal → down → open → up → hold.
The other arm holds its home pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_saivla.envs.model import (
    ARM_JOINTS,
    ARMS,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HOME_ARM_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
)

JOINT_STEP = math.radians(0.9)  # rad per control step
GRIPPER_STEP = 0.0018  # m per control step
CARTESIAN_STEP = 0.006  # m per control step for the IK carrot (0.12 m/s at 20 Hz)
GRASP_HEIGHT = 0.025  # m: lowest grasp-centre height above the table
APPROACH_HEIGHT = 0.12  # m above the grasp height
CARRY_HEIGHT = 0.17  # m: grasp-centre height while carrying
POT_RELEASE_HEIGHT = 0.13  # m: grasp-centre height when releasing over the pot


@dataclass
class Phase:
    position: np.ndarray  # (3,) grasp-centre goal, world frame
    gripper: float  # hand opening goal (m)
    settle: int = 0  # extra control steps to hold once reached
    tolerance: float = 0.004  # m


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis * (angle / (2.0 * math.sin(angle))) if angle < math.pi - 1e-6 else axis * 0.0


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class ScriptedExpert:
    """Expert for one `SaiVLABimanualEnv` (either suite). Call `reset()` after `env.reset()`, then `act()`.

    Args:
        env: the (unwrapped) env; the expert reads its MuJoCo model and state, never writes them.
    """

    def __init__(self, env) -> None:
        import mujoco

        self._mujoco = mujoco
        self.env = env
        model = env.model
        self.scratch = mujoco.MjData(model)
        self.arm = env.spec_task.arm
        self.arm_offset = ARMS.index(self.arm) * 8  # slice of this arm in the 16-D action
        self.dofs = np.array([model.joint(f"{self.arm}/{j}").dofadr[0] for j in ARM_JOINTS])
        self.qpos_adr = np.array([model.joint(f"{self.arm}/{j}").qposadr[0] for j in ARM_JOINTS])
        self.site = model.site(f"{self.arm}/tcp").id
        self.phases: list[Phase] = []
        self.command = np.zeros(16, dtype=np.float32)

    # Planning.

    def reset(self) -> None:
        env = self.env
        self.command = env._target.copy()
        self.phase_index, self.settle_left = 0, None
        task = env.spec_task
        position = env.data.xpos[env._object_body].copy()
        grasp_z = max(position[2], GRASP_HEIGHT)
        # Orientation: the home hand orientation turned about world z to square the fingers with the object.
        self._fk(self.command[self.arm_offset : self.arm_offset + 7])
        home_rotation = self.scratch.site_xmat[self.site].reshape(3, 3).copy()
        yaw = 0.0
        if task.obj.shape == "box":
            object_yaw = env._object_yaw()
            yaw = (object_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        self.rotation = _rot_z(yaw) @ home_rotation
        above = np.array([position[0], position[1], grasp_z + APPROACH_HEIGHT])
        grasp = np.array([position[0], position[1], grasp_z])
        lift = np.array([position[0], position[1], CARRY_HEIGHT])
        if task.suite == "put_in_pot":
            pot = env.data.mocap_pos[env.model.body("pot").mocapid[0]]
            over = np.array([pot[0], pot[1], CARRY_HEIGHT])
            release = np.array([pot[0], pot[1], POT_RELEASE_HEIGHT])
        else:
            dx, dy = task.displacement
            goal = grasp + np.array([dx, dy, 0.0])
            over = np.array([goal[0], goal[1], CARRY_HEIGHT])
            release = goal + np.array([0.0, 0.0, 0.002])
        self.phases = [
            Phase(above, GRIPPER_OPEN),
            Phase(grasp, GRIPPER_OPEN, settle=2, tolerance=0.003),
            Phase(grasp, GRIPPER_CLOSED, settle=6),
            Phase(lift, GRIPPER_CLOSED),
            Phase(over, GRIPPER_CLOSED),
            Phase(release, GRIPPER_CLOSED, settle=4, tolerance=0.003),
            Phase(release, GRIPPER_OPEN, settle=4),
            Phase(release + np.array([0.0, 0.0, 0.10]), GRIPPER_OPEN),
        ]

    # Execution.

    @property
    def done(self) -> bool:
        return self.phase_index >= len(self.phases)

    def act(self) -> np.ndarray:
        """The next 16-D absolute target (this arm moves, the other holds)."""
        if self.done:
            return self.command.copy()
        phase = self.phases[self.phase_index]
        self.command = self.env._target.copy()  # continue from what the env accepted (safety may hold a target)
        sl = slice(self.arm_offset, self.arm_offset + 7)
        q = self.command[sl].astype(np.float64)
        tcp = self._fk(q)
        delta = phase.position - tcp
        distance = float(np.linalg.norm(delta))
        carrot = tcp + delta * min(1.0, CARTESIAN_STEP / max(distance, 1e-9))
        q_goal = self._ik(q, carrot, self.rotation)
        q_new = q + np.clip(q_goal - q, -JOINT_STEP, JOINT_STEP)
        self.command[sl] = np.clip(q_new, JOINT_LOWER, JOINT_UPPER)
        gripper = self.command[self.arm_offset + 7]
        self.command[self.arm_offset + 7] = gripper + np.clip(phase.gripper - gripper, -GRIPPER_STEP, GRIPPER_STEP)

        reached = distance < phase.tolerance and abs(self.command[self.arm_offset + 7] - phase.gripper) < 1e-6
        if reached:
            self.settle_left = phase.settle if self.settle_left is None else self.settle_left - 1
            if self.settle_left <= 0:
                self.phase_index += 1
                self.settle_left = None
        return self.command.copy()

    # Kinematics on the scratch data (the env's own model, so the expert's FK is the sim's FK).

    def _fk(self, q: np.ndarray) -> np.ndarray:
        scratch = self.scratch
        scratch.qpos[:] = self.env.data.qpos
        scratch.qpos[self.qpos_adr] = q
        self._mujoco.mj_kinematics(self.env.model, scratch)
        self._mujoco.mj_comPos(self.env.model, scratch)
        return scratch.site_xpos[self.site].copy()

    def _ik(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Damped least squares on position + orientation, with a null-space pull towards the home posture."""
        model = self.env.model
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        home = np.array(HOME_ARM_QPOS)
        q = q.copy()
        for _ in range(iterations):
            tcp = self._fk(q)
            current = self.scratch.site_xmat[self.site].reshape(3, 3)
            error = np.concatenate([position - tcp, _rotvec(rotation @ current.T)])  # (6,)
            if np.linalg.norm(error[:3]) < 1e-4 and np.linalg.norm(error[3:]) < 1e-3:
                break
            self._mujoco.mj_jacSite(model, self.scratch, jacp, jacr, self.site)
            jac = np.vstack([jacp[:, self.dofs], jacr[:, self.dofs]])  # (6, 7)
            damped = jac.T @ np.linalg.inv(jac @ jac.T + 1e-4 * np.eye(6))  # (7, 6)
            null = np.eye(7) - damped @ jac
            q = q + damped @ error + null @ (0.05 * (home - q))
            q = np.clip(q, JOINT_LOWER, JOINT_UPPER)
        return q
