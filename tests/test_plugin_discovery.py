"""LeRobot finds the plugin the way its CLIs do: by distribution name, in a fresh interpreter."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def _run_python(code: str) -> str:
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=os.environ.copy()
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_distribution_is_listed_under_the_name_lerobot_imports():
    names = _run_python(
        "import importlib.metadata as m; print('\\n'.join(d.metadata['Name'] for d in m.distributions()))"
    ).split()
    assert "lerobot_policy_saivla" in names


def test_register_third_party_plugins_registers_saivla_in_a_fresh_interpreter():
    code = """
import json
from lerobot.configs.policies import PreTrainedConfig
before = "saivla" in PreTrainedConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
cls = PreTrainedConfig.get_choice_class("saivla")
config = cls(device="cpu")
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
policy_cls = get_policy_class("saivla")
preprocessor, postprocessor = make_pre_post_processors(config)
print(json.dumps({"before": before, "module": cls.__module__, "name": cls.__name__,
                  "policy": f"{policy_cls.__module__}.{policy_cls.__name__}",
                  "pipelines": [type(preprocessor).__name__, type(postprocessor).__name__],
                  "K": config.chunk_size, "Nc": config.pons_num_context_tokens, "N": config.cerebrum_interval,
                  "doc": "pons_num_context_tokens" in cls.__doc__}))
"""
    report = json.loads(_run_python(code).strip().splitlines()[-1])
    assert report["before"] is False  # nothing but discovery registered it
    assert report["module"] == "lerobot_saivla.configuration_saivla"
    assert report["name"] == "SaiVLAConfig"
    assert report["policy"] == "lerobot_saivla.modeling_saivla.SaiVLAPolicy"
    assert report["pipelines"] == ["DataProcessorPipeline", "DataProcessorPipeline"]  # PolicyProcessorPipeline alias
    assert (report["K"], report["Nc"], report["N"]) == (20, 24, 5)
    assert report["doc"]


@pytest.mark.integration
def test_lerobot_train_help_lists_the_policy_fields():
    result = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=saivla", "--help"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    for flag in (
        "--policy.cerebrum_model_id",
        "--policy.cerebrum_layer_fractions",
        "--policy.pons_num_context_tokens",
        "--policy.chunk_size",
        "--policy.entropy_cap",
    ):
        assert flag in result.stdout, flag
    assert "Nc: context tokens pooled by the Pons (paper: 24)" in result.stdout


def test_register_third_party_plugins_registers_the_sim_robot_and_teleoperators():
    code = """
import json
from lerobot.robots.config import RobotConfig
from lerobot.teleoperators.config import TeleoperatorConfig
before = "saivla_sim" in RobotConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators.utils import make_teleoperator_from_config
robot = make_robot_from_config(RobotConfig.get_choice_class("saivla_sim")())
teleops = [make_teleoperator_from_config(TeleoperatorConfig.get_choice_class(name)())
           for name in ("saivla_expert", "saivla_pose_stream")]
print(json.dumps({"before": before, "robot": type(robot).__name__, "teleops": [type(t).__name__ for t in teleops],
                  "state": sum(v is float for v in robot.observation_features.values()),
                  "cameras": [k for k, v in robot.observation_features.items() if isinstance(v, tuple)]}))
"""
    report = json.loads(_run_python(code).strip().splitlines()[-1])
    assert report == {
        "before": False,
        "robot": "SaiVLASim",
        "teleops": ["SaiVLAExpert", "SaiVLAPoseStream"],
        "state": 16,  # lerobot-record folds exactly the 16 joints into observation.state
        "cameras": ["main"],
    }
