"""Scripted experts for the bimanual suites: pick-and-place planned in Cartesian space, damped-least-squares IK on
the env's own MuJoCo model, executed as smooth joint-space targets.

Every commanded joint moves at most `JOINT_STEP` per control step (0.9°, inside the ternary grid's δθ = 1° and
far inside Franka's velocity limits) and the hand at most `GRIPPER_STEP` (inside the tokenizer's gripper δ, 5 %
of its 4 cm range), so a SaiVLA policy can track the demonstrations on its ternary grid.

Pick-and-place phases: above the object → down to the grasp → close → lift → over the goal → down → open → up.
The other arm holds its home pose. Cloth folds: each arm pinches a corner, carries it in an arc over the cloth
and lays or drops it on the opposite corner (the plan per task: `FOLD_PLANS`); both arms move at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_saivla.envs.ik import ArmIK, rotation_error
from lerobot_saivla.envs.model import ARMS, GRIPPER_CLOSED, GRIPPER_OPEN, JOINT_LOWER, JOINT_UPPER

JOINT_STEP = math.radians(0.9)  # rad per control step
GRIPPER_STEP = 0.0018  # m per control step
CARTESIAN_STEP = 0.006  # m per control step for the IK carrot (0.12 m/s at 20 Hz)
GRASP_HEIGHT = 0.025  # m: lowest grasp-centre height above the table
APPROACH_HEIGHT = 0.12  # m above the grasp height
CARRY_HEIGHT = 0.17  # m: grasp-centre height while carrying
POT_RELEASE_HEIGHT = 0.13  # m: grasp-centre height when releasing over the pot
CLOTH_PINCH_HEIGHT = 0.023  # m: grasp-centre height that pinches a cloth corner (pads just above the table)
CLOTH_ARC_HEIGHT = 0.10  # m: top of the arc a cloth corner travels when folded
CLOTH_PINCH_INSET = 0.008  # m: the pinch point lies this far inside the corner along its bisector
CLOTH_LAY_HEIGHT = 0.031  # m: grasp-centre height when laying a corner (pads just above the lower layer)
CLOTH_ARC_RATIO = 0.9  # height of the carry arc over half its span (1 = the circle the corner of a stiff sheet traces)
CLOTH_ARC_POINTS = 12  # waypoints of the carry arc
CLOTH_LIFT_HEIGHT = 0.06  # m the open hand rises after laying a corner
CLOTH_GRASPED_OPENING = 0.004  # m: measured finger opening of a hand that has closed on a cloth corner
GRASP_WAIT = 40  # control steps a grasp phase waits at most for the fingers to close
CLOTH_RELEASE_OPENING = 0.012  # m: the hand opens this far to let a laid corner go
CLOTH_RELEASE_RISE = 0.0  # m the hand rises between opening to CLOTH_RELEASE_OPENING and opening fully
CLOTH_FOLLOW = False  # lay the corner where the target corner is when the carry ends (the cloth may slide)
CLOTH_CLEAR = 0.0  # m the opening hand moves off a pad the cloth lies against (Phase.clear)
CLOTH_TURN = True  # turn the hand during the carry so that the corner is laid the way round the flap lies
CLOTH_TURN_RATE = 0.95  # fraction of JOINT_STEP the hand turns per carry step
CLOTH_DROP_PINCH_HEIGHT = 0.021  # m: grasp-centre height of the pinch in the drop plan
CLOTH_DROP_HEIGHT = 0.051  # m: grasp-centre height the drop plan lets a corner go at (3 cm above the pinch)
FOLD_DROP_HEIGHTS: dict[int, float] = {0: 0.031}
"""Per fold_cloth task id: the drop plan's let-go height for that task (default `CLOTH_DROP_HEIGHT`). The small
cloth's half fold towards the robots lets go 1 cm above the pinch height: dropped from 3 cm its slack flap end
falls back under itself into a standing fold (benchmark seeds 0-11: 10/12 at 0.031 m vs 7/12 at 0.051 m); the
other tasks do worse lower (seeds 0-3: 2, 2, 4, 3 of 4 at 0.031 m vs 3, 4, 4, 4 at 0.051 m)."""
FOLD_PLANS: dict[int, str] = {}
"""Plan per fold_cloth task id (default "drop"): "drop" (`_plan_fold_drop`: carry over the arc's midpoint without
turning, open `CLOTH_DROP_HEIGHT` above the target) or "lay" (`_plan_fold`: straight joint-space reach, pinch and
wait for the fingers, both arms in step, turn the hand on a half-ellipse carry, lay the corner on the table, open
in two steps). With the symmetric cloth mesh (`ClothSpec.triangles`) the drop plan does better on every task
(benchmark seeds 0-3: drop 1/4 (0.051 m), 3/4, 4/4, 4/4, 4/4 vs lay 1/4, 2/4, 1/4, 2/4, 0/4), so it is the
default everywhere; the lay plan stays an option."""


@dataclass
class Phase:
    position: np.ndarray  # (3,) grasp-centre goal, world frame
    gripper: float  # hand opening goal (m)
    settle: int = 0  # extra control steps to hold once reached
    tolerance: float = 0.004  # m
    joint_space: bool = False  # move on a straight line in joint space (free space only), not in Cartesian space
    sync: bool = False  # hold once reached until every arm has reached its phase with this sync number
    rotation: np.ndarray | None = None  # (3, 3) hand orientation goal of this phase (default: the arm's)
    rotation_tolerance: float = 0.05  # rad, when ``rotation`` is given
    grasp: bool = False  # also wait (up to GRASP_WAIT steps) until the measured fingers have closed on the cloth
    follow: tuple[int, np.ndarray] | None = None  # (cloth vertex, its planned position): on entering this phase,
    # shift it and the phases after it by how far that vertex has moved since planning (in the table plane)
    clear: float = 0.0  # m: on entering this phase, if the cloth still touches one pad of the opening hand (it
    # lies against the pad's outside), shift this and the later phases this far towards the other pad, so that
    # the touching pad backs off the cloth instead of pushing it along as the hand opens


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _ArmController:
    """Follows one arm's list of phases: a Cartesian carrot, DLS IK, per-step joint and hand rate limits."""

    def __init__(self, expert: ScriptedExpert, arm: str, phases: list[Phase], rotation: np.ndarray) -> None:
        model = expert.env.model
        self.expert, self.arm, self.phases, self.rotation = expert, arm, phases, rotation
        self.offset = ARMS.index(arm) * 8  # slice of this arm in the 16-D action
        self.ik = ArmIK(model, expert.scratch, arm)
        self.phase_index, self.settle_left = 0, None
        self.syncs_reached = 0  # sync phases this arm has reached
        self.uses_sync = any(phase.sync for phase in phases)
        self._joint_goal: np.ndarray | None = None  # IK solution of the current joint-space phase
        self._finger_adr = model.joint(f"{arm}/finger_joint1").qposadr[0]
        self._waited = 0  # control steps this phase has waited for the fingers
        self._shift = np.zeros(3)  # offset of the remaining phases' positions (see Phase.follow)
        self._entered = -1  # the phase whose entry has been handled
        self._pads = [model.geom(f"{arm}/{side}_pad").id for side in ("left", "right")]

    @property
    def done(self) -> bool:
        return self.phase_index >= len(self.phases)

    def _solve_joint_goal(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Joint angles that put the grasp centre at ``position`` (IK iterated to convergence from ``q``)."""
        goal = q.copy()
        for _ in range(60):
            goal = self.ik.solve(goal, position, rotation)
        return goal

    def _clearing(self, distance: float) -> np.ndarray:
        """Horizontal offset (3,) of ``distance`` from the one pad that touches the cloth towards the other pad
        (zero when neither or both touch)."""
        data = self.expert.env.data
        touching = [False, False]
        for contact in data.contact[: data.ncon]:
            if max(int(f) for f in contact.flex) < 0:
                continue
            for index, pad in enumerate(self._pads):
                touching[index] |= pad in (int(contact.geom[0]), int(contact.geom[1]))
        if touching[0] == touching[1]:
            return np.zeros(3)
        toucher, other = (self._pads[0], self._pads[1]) if touching[0] else (self._pads[1], self._pads[0])
        away = data.geom_xpos[other] - data.geom_xpos[toucher]
        away[2] = 0.0
        return distance * away / max(float(np.linalg.norm(away)), 1e-9)

    def step(self, command: np.ndarray) -> None:
        """Write this arm's next 8 targets into ``command`` (16,)."""
        if self.done:
            return
        phase = self.phases[self.phase_index]
        if self._entered != self.phase_index:
            self._entered = self.phase_index
            if phase.follow is not None:
                vertex, planned = phase.follow
                moved = self.expert.env.data.flexvert_xpos[vertex] - planned
                self._shift = np.array([moved[0], moved[1], 0.0])
            if phase.clear > 0.0:
                self._shift = self._shift + self._clearing(phase.clear)
        position = phase.position + self._shift
        sl = slice(self.offset, self.offset + 7)
        q = command[sl].astype(np.float64)
        rotation = self.rotation if phase.rotation is None else phase.rotation
        if phase.joint_space:
            if self._joint_goal is None:
                self._joint_goal = self._solve_joint_goal(q, position, rotation)
            delta_q = self._joint_goal - q
            largest = float(np.abs(delta_q).max())
            q_next = q + delta_q * min(1.0, JOINT_STEP / max(largest, 1e-12))  # uniform scaling: a straight line
            command[sl] = np.clip(q_next, JOINT_LOWER, JOINT_UPPER)
            distance = 0.0 if largest <= JOINT_STEP else math.inf  # at the IK solution
        else:
            tcp = self.expert._fk(self.ik, q)
            delta = position - tcp
            distance = float(np.linalg.norm(delta))
            carrot = tcp + delta * min(1.0, CARTESIAN_STEP / max(distance, 1e-9))
            q_goal = self.ik.solve(q, carrot, rotation)
            command[sl] = np.clip(q + np.clip(q_goal - q, -JOINT_STEP, JOINT_STEP), JOINT_LOWER, JOINT_UPPER)
            if phase.rotation is not None:
                self.ik.forward(command[sl].astype(np.float64))
                hand = self.expert.scratch.site_xmat[self.ik.site].reshape(3, 3)
                if np.linalg.norm(rotation_error(rotation, hand)) > phase.rotation_tolerance:
                    distance = math.inf
        gripper = command[self.offset + 7]
        command[self.offset + 7] = gripper + np.clip(phase.gripper - gripper, -GRIPPER_STEP, GRIPPER_STEP)
        reached = distance < phase.tolerance and abs(command[self.offset + 7] - phase.gripper) < 1e-6
        if reached and phase.grasp and float(self.expert.env.data.qpos[self._finger_adr]) > CLOTH_GRASPED_OPENING:
            self._waited += 1  # the fingers are still closing (they stick and slip on the table and the cloth)
            reached = self._waited > GRASP_WAIT
        if reached:
            if self.settle_left is None and phase.sync:
                self.syncs_reached += 1
            self.settle_left = phase.settle if self.settle_left is None else self.settle_left - 1
            waiting = phase.sync and any(
                c.syncs_reached < self.syncs_reached for c in self.expert.controllers if c.uses_sync
            )
            if self.settle_left <= 0 and not waiting:
                self.phase_index += 1
                self.settle_left, self._joint_goal, self._waited = None, None, 0


class ScriptedExpert:
    """Expert for one `SaiVLABimanualEnv` (any suite). Call `reset()` after `env.reset()`, then `act()`.

    Args:
        env: the (unwrapped) env; the expert reads its MuJoCo model and state, never writes them.
    """

    def __init__(self, env) -> None:
        import mujoco

        self._mujoco = mujoco
        self.env = env
        self.scratch = mujoco.MjData(env.model)
        self.controllers: list[_ArmController] = []

    # Planning.

    def reset(self) -> None:
        env = self.env
        task = env.spec_task
        if task.suite == "fold_cloth":
            if FOLD_PLANS.get(task.task_id, "drop") == "drop":
                self.controllers = [self._plan_fold_drop(arm, start, goal) for arm, start, goal in env.fold_plan()]
                return
            vertices = [task.cloth.vertex(*goal) for _, _, goal in task.folds]
            self.controllers = [
                self._plan_fold(arm, start, goal, vertex)
                for (arm, start, goal), vertex in zip(env.fold_plan(), vertices, strict=True)
            ]
            return
        position = env.data.xpos[env._object_body].copy()
        grasp_z = max(position[2], GRASP_HEIGHT)
        yaw = 0.0
        if task.obj.shape == "box":  # square the fingers with the box faces
            yaw = (env._object_yaw() + math.pi / 4) % (math.pi / 2) - math.pi / 4
        grasp = np.array([position[0], position[1], grasp_z])
        if task.suite == "put_in_pot":
            pot = env.data.mocap_pos[env.model.body("pot").mocapid[0]]
            release = np.array([pot[0], pot[1], POT_RELEASE_HEIGHT])
        else:
            dx, dy = task.displacement
            release = grasp + np.array([dx, dy, 0.002])
        phases = [
            Phase(grasp + np.array([0.0, 0.0, APPROACH_HEIGHT]), GRIPPER_OPEN),
            Phase(grasp, GRIPPER_OPEN, settle=2, tolerance=0.003),
            Phase(grasp, GRIPPER_CLOSED, settle=6),
            Phase(np.array([grasp[0], grasp[1], CARRY_HEIGHT]), GRIPPER_CLOSED),
            Phase(np.array([release[0], release[1], CARRY_HEIGHT]), GRIPPER_CLOSED),
            Phase(release, GRIPPER_CLOSED, settle=4, tolerance=0.003),
            Phase(release, GRIPPER_OPEN, settle=4),
            Phase(release + np.array([0.0, 0.0, 0.10]), GRIPPER_OPEN),
        ]
        self.controllers = [_ArmController(self, task.arm, phases, self._home_rotation(task.arm, yaw))]

    def _pinch_yaw(self, arm: str, start: np.ndarray) -> tuple[float, np.ndarray]:
        """Hand yaw (about world z, from the home pose) that closes the fingers across the corner's bisector, and
        the bisector (2,) from the cloth centre out through the corner ``start``."""
        centre = self.env.data.flexvert_xpos.mean(axis=0)
        bisector = (start - centre)[:2] / max(float(np.linalg.norm((start - centre)[:2])), 1e-9)
        across = np.array([-bisector[1], bisector[0]])  # desired closing axis
        home = self._home_rotation(arm, 0.0)
        closing = home[:2, 1] / max(float(np.linalg.norm(home[:2, 1])), 1e-9)  # hand y axis = closing axis
        yaw = math.atan2(closing[0] * across[1] - closing[1] * across[0], float(closing @ across))
        return (yaw + math.pi / 2) % math.pi - math.pi / 2, bisector  # the two pads are symmetric

    def _plan_fold_drop(self, arm: str, start: np.ndarray, goal: np.ndarray) -> _ArmController:
        """Pinch a cloth corner at ``start``, carry it over the arc's midpoint and let it go `CLOTH_DROP_HEIGHT`
        (per task: `FOLD_DROP_HEIGHTS`) above ``goal``; the hand keeps its yaw."""
        yaw, bisector = self._pinch_yaw(arm, start)
        inward = np.array([*(-CLOTH_PINCH_INSET * bisector), 0.0])
        pinch = np.array([start[0], start[1], CLOTH_DROP_PINCH_HEIGHT]) + inward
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

    def _plan_fold(self, arm: str, start: np.ndarray, goal: np.ndarray, goal_vertex: int) -> _ArmController:
        """Pinch a cloth corner at ``start``, carry it on a half ellipse over the fold line and lay it onto ``goal``.

        The fingers close across the corner's bisector, so both pads land on the table beside the cloth and
        sweep the corner tip between them (pads descending onto the cloth would pierce its thin mesh).
        """
        yaw, bisector = self._pinch_yaw(arm, start)
        inward = np.array([*(-CLOTH_PINCH_INSET * bisector), 0.0])
        pinch = np.array([start[0], start[1], CLOTH_PINCH_HEIGHT]) + inward
        # The fold line is the perpendicular bisector of the two corners: lay the pinch point on its mirror image,
        # so that the corner tip lands on the target corner.
        normal = np.array([*(goal - start)[:2], 0.0]) / max(float(np.linalg.norm((goal - start)[:2])), 1e-9)
        midpoint = np.array([*((start + goal) / 2.0)[:2], 0.0])
        mirrored = pinch - 2.0 * float((pinch - midpoint) @ normal) * normal
        lay = np.array([mirrored[0], mirrored[1], CLOTH_LAY_HEIGHT])
        # Carry the corner on a half ellipse over the fold line (a stiff sheet's corner traces a half circle), so
        # the flap hangs from the hand without dragging the lower half and is laid flat from the fold outwards.
        # The hand turns about the vertical on the way by the angle between the corner's bisector and its mirror
        # image, so that the pinched corner leaves the fingers pointing away from the fold, as in the laid flap.
        mirrored_bisector = bisector - 2.0 * float(bisector @ normal[:2]) * normal[:2]
        turn = math.atan2(
            bisector[0] * mirrored_bisector[1] - bisector[1] * mirrored_bisector[0], float(bisector @ mirrored_bisector)
        )
        if not CLOTH_TURN:
            turn = 0.0
        rotation, turn = self._pinch_and_turn(arm, pinch + np.array([0.0, 0.0, 0.08]), yaw, turn)
        rise = CLOTH_ARC_RATIO * float(np.linalg.norm((lay - pinch)[:2])) / 2.0
        length = math.pi * max(rise, float(np.linalg.norm((lay - pinch)[:2])) / 2.0)
        count = max(CLOTH_ARC_POINTS, math.ceil(abs(turn) / (CLOTH_TURN_RATE * JOINT_STEP)))
        arc = []
        for i in range(1, count):
            angle = math.pi * i / count
            progress = (1.0 - math.cos(angle)) / 2.0
            point = pinch + progress * (lay - pinch) + np.array([0.0, 0.0, rise * math.sin(angle)])
            if turn == 0.0:
                arc.append(Phase(point, GRIPPER_CLOSED, tolerance=0.012))
            else:
                arc.append(
                    Phase(point, GRIPPER_CLOSED, tolerance=max(0.012, 1.5 * length / count),
                          rotation=_rot_z(turn * i / count) @ rotation, rotation_tolerance=0.08)
                )  # fmt: skip
        final = None if turn == 0.0 else _rot_z(turn) @ rotation
        follow = (goal_vertex, goal.copy()) if CLOTH_FOLLOW else None
        phases = [
            Phase(pinch + np.array([0.0, 0.0, 0.08]), GRIPPER_OPEN, joint_space=True),
            Phase(pinch, GRIPPER_OPEN, settle=2, tolerance=0.003),
            Phase(pinch, GRIPPER_CLOSED, settle=6, sync=True, grasp=True),
            *arc,
            Phase(lay, GRIPPER_CLOSED, 4, 0.003, sync=True, rotation=final, rotation_tolerance=0.03, follow=follow),
            Phase(lay, CLOTH_RELEASE_OPENING, settle=4, rotation=final),
            Phase(lay + np.array([0.0, 0.0, CLOTH_RELEASE_RISE]), CLOTH_RELEASE_OPENING, rotation=final),
            Phase(lay + np.array([0.0, 0.0, CLOTH_RELEASE_RISE]), GRIPPER_OPEN, 4, rotation=final, clear=CLOTH_CLEAR),
            Phase(lay + np.array([0.0, 0.0, CLOTH_LIFT_HEIGHT]), GRIPPER_OPEN, rotation=final),
        ]
        return _ArmController(self, arm, phases, rotation)

    def _pinch_and_turn(self, arm: str, above: np.ndarray, yaw: float, turn: float) -> tuple[np.ndarray, float]:
        """The hand orientation to pinch with and the turn to carry with: the pads are symmetric, so the hand may
        pinch at ``yaw`` or ``yaw + pi``, and a half turn may go either way; take the choice that keeps the wrist
        (joint 7) inside its range over the turn and moves the arm least from where it is to ``above`` the pinch."""
        offset = ARMS.index(arm) * 8
        q_now = self.env._target[offset : offset + 7].astype(np.float64)
        controller = _ArmController(self, arm, [], np.eye(3))
        turns = (math.pi, -math.pi) if abs(abs(turn) - math.pi) < 1e-3 else (turn,)
        best, best_cost = (self._home_rotation(arm, yaw), 0.0), math.inf
        for pinch_yaw in (yaw, yaw + math.pi):
            rotation = self._home_rotation(arm, pinch_yaw)
            self._fk(controller.ik, q_now)  # the rest of the robot as measured
            q = controller._solve_joint_goal(q_now, above, rotation)
            turned = controller.ik.forward(q + np.eye(7)[6] * 0.1)[1]
            per_wrist = 1.0 if float(rotation_error(turned, rotation)[2]) > 0 else -1.0  # world yaw per joint-7 rad
            for candidate in turns:
                wrist = q[6] + per_wrist * candidate  # joint 7 after the turn
                inside = min(q[6], wrist) > JOINT_LOWER[6] + 0.15 and max(q[6], wrist) < JOINT_UPPER[6] - 0.15
                cost = float(np.abs(q - q_now).max())
                if inside and cost < best_cost:
                    best, best_cost = (rotation, candidate), cost
        return best

    def _home_rotation(self, arm: str, yaw: float) -> np.ndarray:
        """The home hand orientation (pointing down), turned by ``yaw`` about the world z axis."""
        offset = ARMS.index(arm) * 8
        ik = ArmIK(self.env.model, self.scratch, arm)
        self._fk(ik, self.env._target[offset : offset + 7].astype(np.float64))
        return _rot_z(yaw) @ self.scratch.site_xmat[ik.site].reshape(3, 3).copy()

    # Execution.

    @property
    def done(self) -> bool:
        return all(controller.done for controller in self.controllers)

    def act(self) -> np.ndarray:
        """The next 16-D absolute target (planned arms move, the others hold)."""
        command = self.env._target.copy()  # continue from what the env accepted (safety may hold a target)
        for controller in self.controllers:
            controller.step(command)
        return command

    # Kinematics on the scratch data (the env's own model, so the expert's FK is the sim's FK).

    def _fk(self, ik: ArmIK, q: np.ndarray) -> np.ndarray:
        """Grasp-centre position of ``ik``'s arm at joint angles ``q``, the rest of the robot as measured."""
        self.scratch.qpos[:] = self.env.data.qpos
        return ik.forward(q)[0]
