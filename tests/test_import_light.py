"""`import lerobot_saivla` loads no weights, builds no VLM and compiles no MuJoCo model."""

import json
import subprocess
import sys


def test_import_is_light():
    code = """
import json, sys
import lerobot_policy_saivla, lerobot_saivla, lerobot_saivla.cerebrum, lerobot_saivla.cli
print(json.dumps({
    "mujoco": "mujoco" in sys.modules,
    "qwen3_vl": any(name.startswith("transformers.models.qwen3_vl") for name in sys.modules),
    "bimanual_env": "lerobot_saivla.envs.bimanual_env" in sys.modules,
}))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    assert loaded == {"mujoco": False, "qwen3_vl": False, "bimanual_env": False}
