"""Shipped presets (package data `lerobot_saivla.presets`): whole `lerobot-train` configs in `policy/`, `lerobot-eval`
configs in `env/`. From an installed package: `lerobot_saivla.configuration_saivla.preset_path("saivla_cpu")`."""
