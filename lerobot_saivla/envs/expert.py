"""Scripted experts for the bimanual suites: pick-and-place planned in Cartesian space, damped-least-squares IK on
the env's own MuJoCo model, executed as smooth joint-space targets.

Every commanded joint moves at most `JOINT_STEP` per control step (0.9°, inside the ternary grid's δθ = 1° and
far inside Franka's velocity limits) and the hand at most `GRIPPER_STEP` (inside the tokenizer's gripper δ, 5 %
of its 4 cm range), so a SaiVLA policy can track the demonstrations on its ternary grid.

Pick-and-place phases: above the object → down to the grasp → close → lift → over the goal → down → open → up.
The other arm holds its home pose. A takeover with the object already in the hand (a DAgger recovery from a policy's
carry or set-down) keeps it: carry height → over the goal → down → open → up, the set-down point shifted by the offset
the hand holds the object at (near the goal and below carry height it corrects in place instead of lifting again).
A takeover with the hand already beside the object hovers at its own height (at least `HOVER_MIN` above the
grasp) rather than going back up to the approach height, so a recovery's labels near the object point down
to the grasp, as the demonstrations' do there.

Cloth folds: each arm pinches a corner, carries it in an arc over the cloth
and drops it onto the opposite corner; both arms move at once.

In the env's end-effector mode the expert commands the same plan as grasp-centre poses: the carrot moves at most
`EE_POSITION_STEP` per axis and the orientation at most `EE_ANGLE_STEP` per control step (inside the grids δp = 5 mm
and 1°), and the env's IK maps them to joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_saivla.robot.ik import ArmIK
from lerobot_saivla.robot.kinematics import (
    end_effector_rotation,
    end_effector_state,
    home_rotations,
    rotate_towards,
    rotation_vector,
)
from lerobot_saivla.robot.model import (
    ARM_JOINT_SLICES,
    EE_HAND_INDEX,
    EE_POSITION_SLICES,
    EE_ROTATION_SLICES,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_INDEX,
    HOME_STATE,
    JOINT_LOWER,
    JOINT_UPPER,
)

JOINT_STEP = math.radians(0.9)  # rad per control step
GRIPPER_STEP = 0.0018  # m per control step
CARTESIAN_STEP = 0.006  # m per control step for the IK carrot (0.12 m/s at 20 Hz)
EE_POSITION_STEP = 0.0045  # m per axis and control step of the commanded pose (end-effector mode)
EE_ANGLE_STEP = math.radians(0.9)  # rad per control step of the commanded orientation (end-effector mode)
GRASP_HEIGHT = 0.025  # m: lowest grasp-centre height above the table
APPROACH_HEIGHT = 0.12  # m above the grasp height
CARRY_HEIGHT = 0.17  # m: grasp-centre height while carrying
POT_RELEASE_HEIGHT = 0.13  # m: grasp-centre height when releasing over the pot
HOVER_RADIUS = 0.08  # m: a hand this close (horizontally) to the object it is to grasp does not go back up to
HOVER_MIN = 0.06  # m: ... `APPROACH_HEIGHT` above the grasp; it hovers at its own height, at least this high
HELD_LIFT = 0.01  # m: a touched object this far above where it settled is held (a takeover keeps it in the hand)
HELD_REACH = 0.04  # m: ... by the task arm, whose grasp centre is this close to the object's centre
CLOSED_ON_REACH = 0.015  # m: a hand closing (opening `CLOSED_ON_NARROWING` below open) with its grasp centre this
CLOSED_ON_NARROWING = 0.005  # m: ... close to a touched object resting on the table grasps it: a takeover lifts it
HELD_CORRECT_RADIUS = 0.04  # m: a held object this close to its goal (horizontally), low, is corrected in place
HELD_CLEARANCE = 0.01  # m: ... this far above its set-down height
CLOTH_PINCH_HEIGHT = 0.021  # m: grasp-centre height that pinches a cloth corner (pads just above the table)
CLOTH_ARC_HEIGHT = 0.10  # m: top of the arc a cloth corner travels when folded
CLOTH_PINCH_INSET = 0.008  # m: the pinch point lies this far inside the corner along its bisector
CLOTH_DROP_HEIGHT = 0.051  # m: grasp-centre height the hand lets a corner go at (3 cm above the pinch)
FOLD_DROP_HEIGHTS: dict[int, float] = {0: 0.031}
"""Per fold_cloth task id: the let-go height for that task (default `CLOTH_DROP_HEIGHT`). The small cloth's half
fold towards the robots lets go 1 cm above the pinch height: dropped from 3 cm its slack flap end falls back under
itself into a standing fold (benchmark seeds 0-11: 10/12 at 0.031 m vs 7/12 at 0.051 m); the other tasks do worse
lower (seeds 0-3: 2, 2, 4, 3 of 4 at 0.031 m vs 3, 4, 4, 4 at 0.051 m)."""


@dataclass
class Phase:
    position: np.ndarray  # (3,) grasp-centre goal, world frame
    gripper: float  # hand opening goal (m)
    settle: int = 0  # extra control steps to hold once reached
    tolerance: float = 0.004  # m


def _place(release: np.ndarray) -> list[Phase]:
    """The last phases of a pick-and-place: the grasp centre down to ``release`` (3,), open, back up."""
    return [
        Phase(release, GRIPPER_CLOSED, settle=4, tolerance=0.003),
        Phase(release, GRIPPER_OPEN, settle=4),
        Phase(release + np.array([0.0, 0.0, 0.10]), GRIPPER_OPEN),
    ]


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _ArmController:
    """Follows one arm's list of phases: a Cartesian carrot, DLS IK, per-step joint and hand rate limits."""

    def __init__(self, expert: ScriptedExpert, arm: str, phases: list[Phase], rotation: np.ndarray) -> None:
        model = expert.env.model
        self.expert, self.arm, self.phases, self.rotation = expert, arm, phases, rotation
        self.joints, self.hand = ARM_JOINT_SLICES[arm], HAND_INDEX[arm]  # this arm's part of the 16-D action
        self.ik = ArmIK(model, expert.scratch, arm)
        self.phase_index, self.settle_left = 0, None
        self.pose_rotation = None  # end-effector mode: the commanded orientation, slewed towards `rotation`

    @property
    def done(self) -> bool:
        return self.phase_index >= len(self.phases)

    def _advance(self, phase: Phase, distance: float, gripper: float) -> None:
        """Count the settle steps of a reached phase, then move to the next one."""
        if distance < phase.tolerance and abs(gripper - phase.gripper) < 1e-6:
            self.settle_left = phase.settle if self.settle_left is None else self.settle_left - 1
            if self.settle_left <= 0:
                self.phase_index += 1
                self.settle_left = None

    def step_pose(self, command: np.ndarray) -> None:
        """End-effector mode: write this arm's next 7 targets into the pose command (14,) (`EE_STATE_NAMES`)."""
        if self.done:
            return
        phase = self.phases[self.phase_index]
        positions, rotations = EE_POSITION_SLICES[self.arm], EE_ROTATION_SLICES[self.arm]
        if self.pose_rotation is None:
            self.pose_rotation = end_effector_rotation(self.arm, command[rotations])
        position = command[positions].astype(np.float64)
        position = position + np.clip(phase.position - position, -EE_POSITION_STEP, EE_POSITION_STEP)
        self.pose_rotation = rotate_towards(self.pose_rotation, self.rotation, EE_ANGLE_STEP)
        command[positions] = position
        command[rotations] = rotation_vector(self.pose_rotation @ home_rotations()[self.arm].T)
        hand = EE_HAND_INDEX[self.arm]
        command[hand] = command[hand] + np.clip(phase.gripper - command[hand], -GRIPPER_STEP, GRIPPER_STEP)
        self._advance(phase, float(np.linalg.norm(phase.position - position)), command[hand])

    def step(self, command: np.ndarray) -> None:
        """Write this arm's next 8 targets into ``command`` (16,)."""
        if self.done:
            return
        phase = self.phases[self.phase_index]
        sl = self.joints
        q = command[sl].astype(np.float64)
        tcp = self.expert._fk(self.ik, q)
        delta = phase.position - tcp
        distance = float(np.linalg.norm(delta))
        carrot = tcp + delta * min(1.0, CARTESIAN_STEP / max(distance, 1e-9))
        q_goal = self.ik.solve(q, carrot, self.rotation)
        command[sl] = np.clip(q + np.clip(q_goal - q, -JOINT_STEP, JOINT_STEP), JOINT_LOWER, JOINT_UPPER)
        gripper = command[self.hand]
        command[self.hand] = gripper + np.clip(phase.gripper - gripper, -GRIPPER_STEP, GRIPPER_STEP)
        self._advance(phase, distance, command[self.hand])


class ScriptedExpert:
    """Expert for one `SaiVLABimanualEnv` (any suite). Call `reset()` after `env.reset()`, then `act()`. A `reset()`
    mid-episode takes over from wherever the robot is (a policy's drift): it plans from the object's current pose, the
    task's goal and the target the env last accepted.

    Args:
        env: the (unwrapped) env; the expert reads its MuJoCo model and state, never writes them.
    """

    def __init__(self, env) -> None:
        import mujoco

        self._mujoco = mujoco
        self.env = env
        self.scratch = mujoco.MjData(env.model)
        self.controllers: list[_ArmController] = []
        self.pose_command: np.ndarray | None = None  # end-effector mode: the last (14,) pose command

    # Planning.

    def reset(self) -> None:
        env = self.env
        task = env.spec_task
        # End-effector mode: start from the pose of the joints the env accepted last (the policy's, on a takeover).
        self.pose_command = end_effector_state(env.commanded_target) if env.end_effector else None
        if task.suite == "fold_cloth":
            self.controllers = [self._plan_fold(arm, start, goal) for arm, start, goal in env.fold_plan()]
            return
        position = env.data.xpos[env._object_body].copy()
        yaw = 0.0
        if task.obj.shape == "box":  # square the fingers with the box faces
            yaw = (env._object_yaw() + math.pi / 4) % (math.pi / 2) - math.pi / 4
        rotation = self._home_rotation(task.arm, yaw)
        held = self.held_offset()
        if held is not None:  # a takeover with the object in the hand: carry it on from where it is
            self.controllers = [_ArmController(self, task.arm, self._carry_held(position, held), rotation)]
            return
        closed_on = self.closed_on_offset()
        if closed_on is not None:  # a takeover closing on the object: finish the grasp where the hand is, then carry
            close = Phase(position + closed_on, GRIPPER_CLOSED, settle=6)
            self.controllers = [_ArmController(self, task.arm, [close, *self._carry_held(position, closed_on)],
                                               rotation)]  # fmt: skip
            return
        grasp_z = max(position[2], GRASP_HEIGHT)
        grasp = np.array([position[0], position[1], grasp_z])
        hover = APPROACH_HEIGHT  # from the home pose (50 cm up) the demonstrations' approach height
        tcp = env.data.site_xpos[env.index.tcp_sites[task.arm]]
        if np.linalg.norm(tcp[:2] - grasp[:2]) < HOVER_RADIUS:  # a takeover beside the object: no detour back up
            hover = float(np.clip(tcp[2] - grasp_z, HOVER_MIN, APPROACH_HEIGHT))
        height = POT_RELEASE_HEIGHT if task.suite == "put_in_pot" else grasp_z + 0.002
        release = np.array([*self._goal_xy(), height])
        at_grasp = np.linalg.norm(tcp - grasp) < CLOSED_ON_REACH  # a takeover already down at the object: close
        phases = [
            *([] if at_grasp else [Phase(grasp + np.array([0.0, 0.0, hover]), GRIPPER_OPEN)]),
            Phase(grasp, GRIPPER_OPEN, settle=2, tolerance=0.003),
            Phase(grasp, GRIPPER_CLOSED, settle=6),
            Phase(np.array([grasp[0], grasp[1], CARRY_HEIGHT]), GRIPPER_CLOSED),
            Phase(np.array([release[0], release[1], CARRY_HEIGHT]), GRIPPER_CLOSED),
            *_place(release),
        ]
        self.controllers = [_ArmController(self, task.arm, phases, rotation)]

    def _goal_xy(self) -> np.ndarray:
        """(2,) where the object's centre should end: the pot's axis, or where it settled at reset (it may have moved
        since) moved by the task's displacement."""
        env, task = self.env, self.env.spec_task
        if task.suite == "put_in_pot":
            return np.array(env.data.mocap_pos[env.model.body("pot").mocapid[0]][:2], dtype=np.float64)
        return env._start_xy + np.asarray(task.displacement)

    def _object_and_grasp_centre(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) the object's centre and (3,) the task arm's grasp centre, m (views of the sim's state)."""
        env = self.env
        return env.data.xpos[env._object_body], env.data.site_xpos[env.index.tcp_sites[env.spec_task.arm]]

    def held_offset(self) -> np.ndarray | None:
        """(3,) the task arm's grasp centre minus the object's centre (m) while that hand holds the object — lifted
        `HELD_LIFT` above where it settled, a finger pad on it, the grasp centre within `HELD_REACH` — else None."""
        env = self.env
        position, tcp = self._object_and_grasp_centre()
        lifted = position[2] - env._start_z > HELD_LIFT
        if not (lifted and env._touched_by_hand() and np.linalg.norm(tcp - position) < HELD_REACH):
            return None
        return np.array(tcp - position, dtype=np.float64)

    def closed_on_offset(self) -> np.ndarray | None:
        """(3,) the task arm's grasp centre minus the object's centre (m) while that hand is closing on the object
        where it rests — a finger pad on it, the hand `CLOSED_ON_NARROWING` narrower than open, the grasp centre
        within `CLOSED_ON_REACH` of its centre, not lifted — else None. The demonstrations label this state "close,
        then lift"; a takeover that re-planned from it would open and go back up instead."""
        env = self.env
        position, tcp = self._object_and_grasp_centre()
        opening = float(env.data.qpos[env.index.arm_qpos[HAND_INDEX[env.spec_task.arm]]])
        resting = position[2] - env._start_z <= HELD_LIFT
        closing = opening < GRIPPER_OPEN - CLOSED_ON_NARROWING
        if not (resting and closing and env._touched_by_hand() and np.linalg.norm(tcp - position) < CLOSED_ON_REACH):
            return None
        return np.array(tcp - position, dtype=np.float64)

    def _carry_held(self, position: np.ndarray, offset: np.ndarray) -> list[Phase]:
        """Phases for an object held at ``offset`` (grasp centre minus object centre): the grasp centre goes where
        the object should end plus the offset. Near the goal and low (a set-down gone off) it corrects in place."""
        env, task = self.env, self.env.spec_task
        tcp, goal = position + offset, self._goal_xy()
        if task.suite == "put_in_pot":
            height = POT_RELEASE_HEIGHT
        else:  # the object's centre set down at the height it settled at, the grasp centre held above it
            height = max(env._start_z + offset[2] + 0.002, GRASP_HEIGHT)
        release = np.array([*(goal + offset[:2]), height])
        near = float(np.linalg.norm(position[:2] - goal)) < HELD_CORRECT_RADIUS
        if near and task.suite != "put_in_pot" and tcp[2] < CARRY_HEIGHT - HELD_CLEARANCE:
            above = np.array([release[0], release[1], max(tcp[2], release[2] + HELD_CLEARANCE)])
            carry = [Phase(above, GRIPPER_CLOSED, tolerance=0.003)]
        else:
            carry = [Phase(np.array([tcp[0], tcp[1], CARRY_HEIGHT]), GRIPPER_CLOSED),
                     Phase(np.array([release[0], release[1], CARRY_HEIGHT]), GRIPPER_CLOSED)]  # fmt: skip
        return carry + _place(release)

    def _plan_fold(self, arm: str, start: np.ndarray, goal: np.ndarray) -> _ArmController:
        """Pinch a cloth corner at ``start``, carry it in an arc and drop it onto ``goal``.

        The fingers close across the corner's bisector, so both pads land on the table beside the cloth and
        sweep the corner tip between them (pads descending onto the cloth would pierce its thin mesh).
        """
        centre = self.env.data.flexvert_xpos.mean(axis=0)
        bisector = (start - centre)[:2] / max(float(np.linalg.norm((start - centre)[:2])), 1e-9)
        across = np.array([-bisector[1], bisector[0]])  # desired closing axis
        home = self._home_rotation(arm, 0.0)
        closing = home[:2, 1] / max(float(np.linalg.norm(home[:2, 1])), 1e-9)  # hand y axis = closing axis
        yaw = math.atan2(closing[0] * across[1] - closing[1] * across[0], float(closing @ across))
        yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2  # the two pads are symmetric
        inward = np.array([*(-CLOTH_PINCH_INSET * bisector), 0.0])
        pinch = np.array([start[0], start[1], CLOTH_PINCH_HEIGHT]) + inward
        lay = np.array([goal[0], goal[1], FOLD_DROP_HEIGHTS.get(self.env.spec_task.task_id, CLOTH_DROP_HEIGHT)])
        middle = (pinch + lay) / 2.0
        phases = [
            Phase(pinch + np.array([0.0, 0.0, 0.08]), GRIPPER_OPEN),
            Phase(pinch, GRIPPER_OPEN, settle=2, tolerance=0.003),
            Phase(pinch, GRIPPER_CLOSED, settle=6),
            Phase(np.array([middle[0], middle[1], CLOTH_ARC_HEIGHT]), GRIPPER_CLOSED, tolerance=0.01),
            Phase(lay, GRIPPER_CLOSED, settle=4),
            Phase(lay, GRIPPER_OPEN, settle=8),
            Phase(lay + np.array([0.0, 0.0, 0.08]), GRIPPER_OPEN),
        ]
        return _ArmController(self, arm, phases, self._home_rotation(arm, yaw))

    def _home_rotation(self, arm: str, yaw: float) -> np.ndarray:
        """The home hand orientation (pointing down), turned by ``yaw`` about the world z axis (from the home pose,
        not the current one: an expert taking over from a policy keeps the demonstrations' orientation)."""
        ik = ArmIK(self.env.model, self.scratch, arm)
        self._fk(ik, HOME_STATE[ARM_JOINT_SLICES[arm]].astype(np.float64))
        return _rot_z(yaw) @ self.scratch.site_xmat[ik.site].reshape(3, 3).copy()

    # Execution.

    @property
    def done(self) -> bool:
        return all(controller.done for controller in self.controllers)

    def act(self) -> np.ndarray:
        """The next absolute target (planned arms move, the others hold): 16 joint targets, or in the env's
        end-effector mode the 14-D pose command."""
        if self.pose_command is not None:
            command = self.pose_command.copy()
            for controller in self.controllers:
                controller.step_pose(command)
            self.pose_command = command
            return command.astype(np.float32)
        command = self.env.commanded_target  # continue from what the env accepted (safety may hold a target)
        for controller in self.controllers:
            controller.step(command)
        return command

    # Kinematics on the scratch data (the env's own model, so the expert's FK is the sim's FK).

    def _fk(self, ik: ArmIK, q: np.ndarray) -> np.ndarray:
        """Grasp-centre position of ``ik``'s arm at joint angles ``q``, the rest of the robot as measured."""
        self.scratch.qpos[:] = self.env.data.qpos
        return ik.forward(q)[0]
