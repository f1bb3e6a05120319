"""The robot description of the bimanual sim, below both the policy and the env: the MJCF model and its named
indices (`model`), forward kinematics from `observation.state` (`kinematics`), inverse kinematics (`ik`) and the
cameras' calibration, projection and hand geometry (`camera`), as one would have a URDF and a calibration file for a
real robot. Nothing is compiled at import time."""
