"""The bimanual MuJoCo environment `saivla_bimanual` (two Franka Panda arms, D = 16) and its task suites.

Importing this package registers the Gymnasium ids (cheap: no MuJoCo model is compiled until an env is made):

    lerobot_saivla/BimanualPutInPot-v0        (task_id 0..9)
    lerobot_saivla/BimanualMoveByDistance-v0  (task_id 0..9)
    lerobot_saivla/BimanualFoldCloth-v0       (task_id 0..4, experimental)

    gymnasium.make("lerobot_saivla/BimanualPutInPot-v0", task_id=3, observation_height=256, observation_width=256)
"""

from gymnasium.envs.registration import register, registry

GYM_NAMESPACE = "lerobot_saivla"
GYM_IDS = {
    "put_in_pot": f"{GYM_NAMESPACE}/BimanualPutInPot-v0",
    "move_by_distance": f"{GYM_NAMESPACE}/BimanualMoveByDistance-v0",
    "fold_cloth": f"{GYM_NAMESPACE}/BimanualFoldCloth-v0",  # experimental: flex cloth, ~16 steps/s on a CPU
}

for _suite, _gym_id in GYM_IDS.items():
    if _gym_id not in registry:
        register(
            id=_gym_id,
            entry_point="lerobot_saivla.envs.bimanual_env:SaiVLABimanualEnv",
            kwargs={"task": _suite},
            max_episode_steps=500,
        )

__all__ = ["GYM_IDS", "GYM_NAMESPACE"]
