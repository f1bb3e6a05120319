"""lerobot_saivla: the SaiVLA-0 Cerebrum / Pons / Cerebellum architecture as a LeRobot plugin.

Importing this package registers the `saivla` policy config, the `saivla_bimanual` env config (and the env's
Gymnasium ids), the `saivla_sim` robot and the `saivla_expert` / `saivla_pose_stream` teleoperators with LeRobot.
It stays light: no weights are loaded, no VLM is built and no MuJoCo model is compiled until you ask for one.
"""

from lerobot_saivla.configuration_saivla import SaiVLAConfig
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
from lerobot_saivla.recording import SaiVLAExpertConfig, SaiVLAPoseStreamConfig, SaiVLASimConfig

__version__ = "0.1.0"

__all__ = [
    "SaiVLABimanualEnvConfig",
    "SaiVLAConfig",
    "SaiVLAExpertConfig",
    "SaiVLAPoseStreamConfig",
    "SaiVLASimConfig",
    "__version__",
]
