"""The compute-aware evaluation CLI on tiny checkpoints: reports with mean ± std over runs, resume, any policy."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.eval.runner import EPISODES_FILE, EvalConfig, evaluate
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

pytestmark = pytest.mark.integration

SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval") / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=24, image_size=(32, 32))
    return LeRobotDataset("local/saivla_sim_tiny", root=root)


def _checkpoint(policy_config, dataset, directory: Path) -> Path:
    torch.manual_seed(0)
    policy = make_policy(policy_config, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(directory)
    return directory


def test_eval_cli_writes_reports_with_mean_and_std_and_resumes(dataset, tmp_path):
    checkpoint = _checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), dataset, tmp_path / "saivla")
    output = tmp_path / "eval"
    command = [SAIVLA, "eval", "--policy-path", str(checkpoint), "--output-dir", str(output), "--tasks",
               "move_by_distance:1", "--runs", "2", "--episodes", "2", "--batch-size", "2", "--image-size", "32",
               "32", "--episode-length", "12"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    for name in ("results.json", "results.md", "success.png", "jitter_hist.png", "latency.png", EPISODES_FILE):
        assert (output / name).stat().st_size > 0, name
    results = json.loads((output / "results.json").read_text())
    task = results["tasks"]["move_by_distance/1"]
    assert sorted(task["runs"]) == ["0", "1"] and all(run["episodes"] == 2 for run in task["runs"].values())
    assert set(task["summary"]["success"]) == {"mean", "std", "n"} and task["summary"]["success"]["n"] == 2
    compute = results["compute"]
    assert compute["f_fwd"] == pytest.approx(20 / 4) and compute["f_eff"] == pytest.approx(20.0)
    assert compute["flops_brain_once"] > 0 and compute["flops_cere_per_fwd"] > 0
    assert compute["latency"]["cerebrum"]["calls"] == 2 * 2  # one per batch at reset + one N = 2 chunks later
    assert compute["C_flops_per_s"] == pytest.approx(
        compute["f_fwd"] / 2 * compute["flops_brain_once"] + compute["f_fwd"] * compute["flops_cere_per_fwd"]
    )
    assert "± " in (output / "results.md").read_text()
    seeds = [json.loads(line)["seed"] for line in (output / EPISODES_FILE).read_text().splitlines()]
    assert sorted(seeds) == [0, 1, 1000, 1001]  # run r, episode e → seed 1000 r + e, below the generators' range

    # Interrupted after the first run: drop run 1's episodes; the rerun evaluates only those.
    lines = (output / EPISODES_FILE).read_text().splitlines()
    kept = [line for line in lines if json.loads(line)["run"] == 0]
    (output / EPISODES_FILE).write_text("\n".join(kept) + "\n" + '{"suite": "move_by_dis')  # and a cut line
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    records = [json.loads(line) for line in (output / EPISODES_FILE).read_text().splitlines()[len(kept) :]]
    assert sorted((r["run"], r["episode"]) for r in records) == [(1, 0), (1, 1)]


def test_the_same_harness_evaluates_lerobot_act(dataset, tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    config = ACTConfig(
        device="cpu", pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
        n_encoder_layers=1, n_decoder_layers=1, chunk_size=6, n_action_steps=6, latent_dim=8,
    )  # fmt: skip
    checkpoint = _checkpoint(config, dataset, tmp_path / "act")
    results = evaluate(
        EvalConfig(policy_path=str(checkpoint), output_dir=tmp_path / "eval", suites={"put_in_pot": [0]}, runs=1,
                   episodes=1, batch_size=1, image_size=(32, 32), episode_length=12),
        progress=False,
    )  # fmt: skip
    compute = results["compute"]
    assert results["policy_type"] == "act" and compute["cerebrum_interval"] is None
    assert compute["flops_brain_once"] == 0 and compute["flops_cere_per_fwd"] > 0
    assert compute["latency"]["cerebellum"]["calls"] == 2  # 12 steps / 6 per chunk
    assert compute["C_flops_per_s"] == pytest.approx(20 / 6 * compute["flops_cere_per_fwd"])
    assert results["tasks"]["put_in_pot/0"]["summary"]["success"]["n"] == 1
