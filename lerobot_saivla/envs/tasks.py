"""The paper's task suites (§Experiments "planned suites"; §Precision-Control Tasks) for the bimanual sim.

Each task has an instruction, the JSON prompt fields, its objects, the arm that solves it, seeded spawn regions,
a success criterion and a max horizon. All randomness is drawn from the env's RNG seeded at ``reset(seed=...)``.

- ``put_in_pot``: 10 tasks, 5 objects × 2 placements (left half of the table: left arm; right half: right arm).
  Success: the object rests inside the pot (centre within 6.5 cm of the pot axis, below the rim) and neither
  hand touches it.
- ``move_by_distance``: 10 tasks "move the <object> <direction> by <d> cm". Success: the object rests, released,
  within 1 cm (xy) of its start position plus the commanded displacement. Position and yaw errors are reported.
- ``fold_cloth`` (experimental: the flex cloth makes physics ~10x slower): 5 tasks, half folds with both arms
  and diagonal folds with one arm. Success: every folded corner lies within 3 cm of its target corner, no hand
  touches the cloth and the cloth has settled.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_saivla.robot.model import ClothSpec, ObjectSpec

OBJECTS: dict[str, ObjectSpec] = {
    "red cube": ObjectSpec("red_cube", "box", (0.02, 0.02, 0.02), (0.85, 0.12, 0.1, 1.0)),
    "blue cube": ObjectSpec("blue_cube", "box", (0.02, 0.02, 0.02), (0.15, 0.3, 0.85, 1.0)),
    "green cylinder": ObjectSpec("green_cylinder", "cylinder", (0.02, 0.025), (0.15, 0.7, 0.25, 1.0)),
    "yellow block": ObjectSpec("yellow_block", "box", (0.018, 0.03, 0.02), (0.95, 0.8, 0.1, 1.0)),
    "purple ball": ObjectSpec("purple_ball", "sphere", (0.022,), (0.55, 0.2, 0.7, 1.0), mass=0.04),
}

SUITES = ("put_in_pot", "move_by_distance", "fold_cloth")
DIRECTIONS = {"left": (0.0, 1.0), "right": (0.0, -1.0), "forward": (1.0, 0.0), "backward": (-1.0, 0.0)}
"""Directions in the world frame as seen from the robots: left = +y, forward = +x (away from the robots)."""

POT_INNER_RADIUS = 0.065  # m, success radius of the object centre around the pot axis
POT_RIM_HEIGHT = 0.085  # m
MOVE_TOLERANCE = 0.01  # m, success tolerance of move_by_distance (paper: precision tasks, ≤ 1 cm)
FOLD_TOLERANCE = 0.03  # m, each folded corner must lie within this distance of its target corner
CLOTH_REST_SPEED = 0.02  # m/s: a fold counts once every cloth vertex moves slower than this (the cloth has settled)


@dataclass(frozen=True)
class TaskSpec:
    """One task of a suite. Regions are ((x_min, x_max), (y_min, y_max)) on the table top, in metres."""

    suite: str
    task_id: int
    object_name: str
    arm: str
    object_region: tuple[tuple[float, float], tuple[float, float]]
    max_steps: int
    pot_region: tuple[tuple[float, float], tuple[float, float]] | None = None
    direction: str | None = None
    distance_cm: float | None = None
    cloth: ClothSpec | None = None
    # fold_cloth: (arm, corner to pick, corner to lay it on); corners as (ix, iy) vertex grid indices.
    folds: tuple[tuple[str, tuple[int, int], tuple[int, int]], ...] = ()
    fold_text: str = ""

    @property
    def obj(self) -> ObjectSpec | None:
        return OBJECTS.get(self.object_name)

    @property
    def displacement(self) -> tuple[float, float]:
        """Commanded (dx, dy) in metres for move_by_distance (zero otherwise)."""
        if self.direction is None or self.distance_cm is None:
            return (0.0, 0.0)
        ux, uy = DIRECTIONS[self.direction]
        return (ux * self.distance_cm / 100.0, uy * self.distance_cm / 100.0)

    @property
    def instruction(self) -> str:
        if self.suite == "put_in_pot":
            return f"put the {self.object_name} into the pot"
        if self.suite == "fold_cloth":
            return self.fold_text
        return f"move the {self.object_name} {self.direction} by {self.distance_cm:g} cm"

    @property
    def prompt_fields(self) -> dict[str, object]:
        """The JSON prompt fields of the paper's structured prompt (goal, constraints, objects, failures, env)."""
        if self.suite == "put_in_pot":
            constraints = ["release the object inside the pot", "do not knock the pot", f"use the {self.arm} arm"]
            objects = [self.object_name, "pot"]
            failures = [f"the {self.object_name} slips from the hand", f"the {self.object_name} lands outside the pot"]
        elif self.suite == "fold_cloth":
            constraints = ["pinch the corners, do not drag the cloth", "lay the corners on their targets"]
            objects = ["cloth"]
            failures = ["a corner slips out of the hand", "the cloth is folded unevenly"]
        else:
            constraints = [f"end within {MOVE_TOLERANCE * 100:g} cm of the target", "keep the object upright"]
            objects = [self.object_name]
            failures = ["the object is moved too far or too little", "the object tips over"]
        return {
            "goal": self.instruction,
            "constraints": constraints,
            "objects": objects,
            "failure_cases": failures,
            "environment": "a table with two franka panda arms and a main camera in front",
        }


def _put_in_pot_tasks() -> list[TaskSpec]:
    tasks = []
    names = ["red cube", "blue cube", "green cylinder", "yellow block", "purple ball"]
    sides = {"left": ((-0.08, 0.10), (0.20, 0.32)), "right": ((-0.08, 0.10), (-0.32, -0.20))}
    for name in names:
        for arm, region in sides.items():
            tasks.append(
                TaskSpec(
                    suite="put_in_pot",
                    task_id=len(tasks),
                    object_name=name,
                    arm=arm,
                    object_region=region,
                    pot_region=((0.0, 0.08), (-0.04, 0.04)),
                    max_steps=400,
                )
            )
    return tasks


def _move_by_distance_tasks() -> list[TaskSpec]:
    # (object, direction, cm, arm, start region): start regions keep the target on the arm's side of the table.
    specs = [
        ("red cube", "left", 10, "left", ((-0.05, 0.10), (0.08, 0.16))),
        ("red cube", "right", 10, "right", ((-0.05, 0.10), (-0.16, -0.08))),
        ("red cube", "forward", 10, "left", ((-0.10, 0.00), (0.18, 0.30))),
        ("red cube", "backward", 10, "right", ((0.05, 0.12), (-0.30, -0.18))),
        ("blue cube", "left", 5, "left", ((-0.05, 0.10), (0.12, 0.22))),
        ("blue cube", "right", 5, "right", ((-0.05, 0.10), (-0.22, -0.12))),
        ("blue cube", "forward", 15, "right", ((-0.12, -0.05), (-0.30, -0.18))),
        ("blue cube", "backward", 5, "left", ((0.00, 0.10), (0.18, 0.30))),
        ("green cylinder", "left", 15, "left", ((-0.05, 0.10), (0.05, 0.12))),
        ("green cylinder", "forward", 5, "right", ((-0.08, 0.05), (-0.30, -0.18))),
    ]
    return [
        TaskSpec(
            suite="move_by_distance",
            task_id=i,
            object_name=name,
            arm=arm,
            object_region=region,
            direction=direction,
            distance_cm=cm,
            max_steps=360,
        )
        for i, (name, direction, cm, arm, region) in enumerate(specs)
    ]


def _fold_cloth_tasks() -> list[TaskSpec]:
    """Half folds with both arms and diagonal folds with one arm. ix grows away from the robots (+x), iy to
    their left (+y); corner n = count - 1."""
    small, large = ClothSpec(count=9), ClothSpec(count=11)
    specs = []
    for cloth, text_size in ((small, ""), (large, " large")):
        n = cloth.count - 1
        specs.append(
            (cloth, f"fold the{text_size} cloth in half towards the robots",
             (("left", (n, n), (0, n)), ("right", (n, 0), (0, 0))))
        )  # fmt: skip
    n = small.count - 1
    specs.insert(
        1, (small, "fold the cloth in half away from the robots", (("left", (0, n), (n, n)), ("right", (0, 0), (n, 0))))
    )
    specs.insert(
        2, (small, "fold the far left corner of the cloth onto the near right corner", (("left", (n, n), (0, 0)),))
    )
    specs.insert(
        3, (small, "fold the far right corner of the cloth onto the near left corner", (("right", (n, 0), (0, n)),))
    )
    return [
        TaskSpec(
            suite="fold_cloth",
            task_id=i,
            object_name="cloth",
            arm=folds[0][0],
            object_region=((-0.02, 0.04), (-0.02, 0.02)),
            max_steps=500,
            cloth=cloth,
            folds=folds,
            fold_text=text,
        )
        for i, (cloth, text, folds) in enumerate(specs)
    ]


TASKS: dict[str, list[TaskSpec]] = {
    "put_in_pot": _put_in_pot_tasks(),
    "move_by_distance": _move_by_distance_tasks(),
    "fold_cloth": _fold_cloth_tasks(),
}


def get_task(suite: str, task_id: int) -> TaskSpec:
    if suite not in TASKS:
        raise ValueError(f"Unknown task suite {suite!r}; expected one of {list(TASKS)} (--env.task=<suite>).")
    tasks = TASKS[suite]
    if not 0 <= task_id < len(tasks):
        raise ValueError(f"Suite {suite!r} has task ids 0..{len(tasks) - 1}, got {task_id}.")
    return tasks[task_id]
