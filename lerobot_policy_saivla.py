"""Import shim: LeRobot's plugin discovery imports the distribution by its name, `lerobot_policy_saivla`."""

import lerobot_saivla  # noqa: F401  (registers the `saivla` policy config)
