"""lerobot_saivla: the SaiVLA-0 Cerebrum / Pons / Cerebellum architecture as a LeRobot plugin.

Importing this package registers the `saivla` policy config and the `saivla_bimanual` env config with LeRobot
(and the env's Gymnasium ids). It stays light: no weights are
loaded, no VLM is built and no MuJoCo model is compiled until you ask for one.
"""

from lerobot_saivla.configuration_saivla import SaiVLAConfig
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig

__version__ = "0.1.0"

__all__ = ["SaiVLABimanualEnvConfig", "SaiVLAConfig", "__version__"]
