"""LeRobot `EnvConfig` for the bimanual sim: ``--env.type=saivla_bimanual --env.task=<suite>[,<suite>]``.

Builds multi-task vector envs ``{suite: {task_id: VectorEnv}}`` as LeRobot's LIBERO config does, with
`features` / `features_map` so `lerobot-eval` runs any LeRobot policy on it and passes the task string.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_saivla.envs import GYM_IDS
from lerobot_saivla.envs.tasks import TASKS
from lerobot_saivla.robot.model import (
    ACTION_DIM,
    ACTION_MODES,
    ARMS,
    CONTROL_FPS,
    EE_ACTION_DIM,
    ENVIRONMENT_STATE_NAMES,
)

EVAL_SEED_LIMIT = 1_000_000
"""Evaluation seeds (lerobot-eval's --seed and the per-episode offsets) stay below this; the dataset generators
draw their seeds from [EVAL_SEED_LIMIT, ∞), so evaluation never replays a training episode."""


@EnvConfig.register_subclass("saivla_bimanual")
@dataclass
class SaiVLABimanualEnvConfig(EnvConfig):
    """Args:
    task: one suite or a comma-separated list ("put_in_pot", "move_by_distance").
    task_ids: task ids to build within each suite (null: all).
    episode_length: horizon override in control steps (null: each task's own max horizon).
    observation_height / observation_width: main view size (paper: 800 x 1028; 256 x 256 for fast runs).
    wrist_cameras: add both hands' wrist cameras (`wrist_size` pixels).
    invalid_action: "raise" or "reject" a NaN / wrong-shape action.
    environment_state: add the privileged object pose + goal (10,) as `observation.environment_state` (object
        tasks; upper-bound experiments, see `SaiVLABimanualEnv`).
    action_mode: "joint" (16-D joint targets, the paper's robot) or "end_effector" (14-D grasp-centre poses and
        hand openings, mapped by IK; the state carries the same quantities).
    """

    task: str = "put_in_pot"
    task_ids: list[int] | None = None
    fps: int = CONTROL_FPS
    episode_length: int | None = None
    observation_height: int = 800
    observation_width: int = 1028
    wrist_cameras: bool = False
    wrist_size: tuple[int, int] = (128, 128)
    invalid_action: str = "raise"
    render_mode: str = "rgb_array"
    roi_visibility: bool = False
    environment_state: bool = False
    action_mode: str = "joint"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels/main": f"{OBS_IMAGES}.main",
            **{f"pixels/{arm}_wrist": f"{OBS_IMAGES}.{arm}_wrist" for arm in ARMS},
        }
    )

    def __post_init__(self) -> None:
        for suite in self.suites:
            if suite not in TASKS:
                raise ValueError(f"Unknown saivla_bimanual suite {suite!r}; expected one of {list(TASKS)}.")
        if self.fps != CONTROL_FPS:
            raise ValueError(f"The sim's control rate is fixed at {CONTROL_FPS} Hz; got --env.fps={self.fps}.")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"--env.action_mode must be one of {ACTION_MODES}; got {self.action_mode!r}.")
        width = EE_ACTION_DIM if self.action_mode == "end_effector" else ACTION_DIM
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(width,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(width,)),
            "pixels/main": PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            ),
        }
        if self.wrist_cameras:
            for arm in ARMS:
                self.features[f"pixels/{arm}_wrist"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(*self.wrist_size, 3)
                )
        if self.environment_state:
            self.features["environment_state"] = PolicyFeature(
                type=FeatureType.ENV, shape=(len(ENVIRONMENT_STATE_NAMES),)
            )

    @property
    def suites(self) -> list[str]:
        return [s.strip() for s in (self.task or "").split(",") if s.strip()]

    @property
    def package_name(self) -> str:
        return "lerobot_saivla.envs"

    @property
    def gym_id(self) -> str:
        return GYM_IDS[self.suites[0]]

    @property
    def gym_kwargs(self) -> dict:
        return {
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "wrist_cameras": self.wrist_cameras,
            "wrist_size": tuple(self.wrist_size),
            "invalid_action": self.invalid_action,
            "render_mode": self.render_mode,
            "roi_visibility": self.roi_visibility,
            "environment_state": self.environment_state,
            "action_mode": self.action_mode,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        """{suite: {task_id: VectorEnv of n_envs copies}}."""
        import gymnasium as gym

        env_cls = gym.vector.AsyncVectorEnv if (use_async_envs and n_envs > 1) else gym.vector.SyncVectorEnv
        envs: dict[str, dict[int, gym.vector.VectorEnv]] = {}
        for suite in self.suites:
            ids = range(len(TASKS[suite])) if self.task_ids is None else self.task_ids
            envs[suite] = {}
            for task_id in ids:
                spec = TASKS[suite][task_id] if 0 <= task_id < len(TASKS[suite]) else None
                if spec is None:
                    raise ValueError(f"Suite {suite!r} has task ids 0..{len(TASKS[suite]) - 1}; got {task_id}.")
                horizon = self.episode_length or spec.max_steps

                def make(suite=suite, task_id=task_id, horizon=horizon):
                    return gym.make(
                        GYM_IDS[suite],
                        task_id=task_id,
                        max_episode_steps=horizon,
                        disable_env_checker=self.disable_env_checker,
                        **self.gym_kwargs,
                    )

                kwargs = {"context": "forkserver"} if env_cls is gym.vector.AsyncVectorEnv else {}
                envs[suite][task_id] = env_cls([make for _ in range(n_envs)], **kwargs)
        return envs
