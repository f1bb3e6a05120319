"""Recording datasets of the bimanual sim with LeRobot's tools and with the fast generator.

Importing this package registers with LeRobot the robot ``saivla_sim`` and the teleoperators ``saivla_expert``
and ``saivla_pose_stream`` (configs only: the sim is built when the robot connects).
"""

from lerobot_saivla.recording.config_saivla_expert import SaiVLAExpertConfig
from lerobot_saivla.recording.config_saivla_pose_stream import SaiVLAPoseStreamConfig
from lerobot_saivla.recording.config_saivla_sim import SaiVLASimConfig

__all__ = ["SaiVLAExpertConfig", "SaiVLAPoseStreamConfig", "SaiVLASimConfig"]
