"""The compute-aware evaluation CLI on tiny checkpoints: reports with mean ± std over runs, resume, any policy."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.eval.runner import EPISODES_FILE, EvalConfig, PolicyDriver, evaluate
from lerobot_saivla.robot.model import STATE_NAMES
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

pytestmark = pytest.mark.integration

SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval") / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=24, image_size=(32, 32))
    return LeRobotDataset("local/saivla_sim_tiny", root=root)


def _checkpoint(policy_config, dataset, directory: Path) -> Path:
    return save_checkpoint(policy_config, dataset.meta, directory)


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
    distribution = task["summary"]["error_distribution"]  # precision task: error distributions over episodes
    assert distribution["position_error"]["n"] == 4 and distribution["orientation_error"]["n"] == 4
    p = distribution["position_error"]
    assert p["p10"] <= p["p50"] <= p["p90"] <= p["max"] and task["summary"]["orientation_error_median"]["n"] == 2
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
    # Progress short of success, per episode (m) and as medians over episodes, mean ± std over runs.
    for record in map(json.loads, (output / EPISODES_FILE).read_text().splitlines()):
        assert record["closest_approach"] > 0 and record["object_moved"] >= 0 and record["object_lifted"] > -0.01
        # Safety interventions and the hands' saturation at fully open / closed are rates of the episode's steps.
        assert 0 <= record["intervention_rate"] <= 1 and 0 <= record["hand_saturation_rate"] <= 1
        assert record["hand_saturation_rate"] * record["steps"] == pytest.approx(
            round(record["hand_saturation_rate"] * record["steps"])
        )
        # Which dimension the safety clip held: a per-dimension rate, each a part of the safety interventions.
        for key in ("joint_limit_rate_per_dim", "speed_limit_rate_per_dim"):
            rates = np.array(record[key])
            assert rates.shape == (16,) and np.all(rates <= record["intervention_rate"] + 1e-9)
            np.testing.assert_allclose(rates * record["steps"], np.round(rates * record["steps"]), atol=1e-9)
        assert record["joint_limit_rate_per_dim"][7] == record["joint_limit_rate_per_dim"][15] == 0  # hands: no
    assert task["summary"]["hand_saturation_rate"]["n"] == 2
    clamps = task["summary"]["safety_clamps_per_dim"]
    assert list(clamps["speed_limit_rate_per_dim"]) == list(STATE_NAMES)
    assert all(task["summary"][f"{name}_median"]["n"] == 2 for name in ("closest_approach", "object_moved",
                                                                         "object_lifted"))  # fmt: skip
    assert "| move_by_distance/1 | " in (output / "results.md").read_text().split("closest approach cm")[1]

    # Interrupted after the first run: drop run 1's episodes; the rerun evaluates only those.
    lines = (output / EPISODES_FILE).read_text().splitlines()
    kept = [line for line in lines if json.loads(line)["run"] == 0]
    older = json.loads(kept[0])  # as an evaluation before the safety / saturation split recorded it
    for key in ("hand_saturation_rate", "joint_limit_rate_per_dim", "speed_limit_rate_per_dim"):
        del older[key]
    kept[0] = json.dumps(older)
    (output / EPISODES_FILE).write_text("\n".join(kept) + "\n" + '{"suite": "move_by_dis')  # and a cut line
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    records = [json.loads(line) for line in (output / EPISODES_FILE).read_text().splitlines()[len(kept) :]]
    assert sorted((r["run"], r["episode"]) for r in records) == [(1, 0), (1, 1)]
    assert json.loads((output / "results.json").read_text())["episodes_before_saturation_split"] == 1
    assert "before safety interventions and the hands' saturation were counted apart" in rerun.stderr

    # Resuming the folder with another inference setting would mix two evaluations: refused, nothing written.
    before = (output / EPISODES_FILE).read_text()
    mixed = subprocess.run([*command, "--policy-override", "ema_alpha=0.5"], capture_output=True, text=True,
                           timeout=600, env=ENV)  # fmt: skip
    assert mixed.returncode != 0 and "ema_alpha" in mixed.stderr and "another --output-dir" in mixed.stderr
    assert (output / EPISODES_FILE).read_text() == before


def test_a_resume_follows_a_moved_checkpoints_last_link_and_refuses_the_new_checkpoint(tmp_path):
    from lerobot_saivla.eval.runner import SETTINGS_FILE, EvalConfig, _check_settings

    for step in ("000050", "000100"):
        (tmp_path / "checkpoints" / step / "pretrained_model").mkdir(parents=True)
    last = tmp_path / "checkpoints" / "last"
    last.symlink_to("000050")
    config = EvalConfig(policy_path=str(last / "pretrained_model"), output_dir=tmp_path / "eval")
    config.output_dir.mkdir()
    _check_settings(config)
    saved = json.loads((config.output_dir / SETTINGS_FILE).read_text())
    assert saved["policy_resolved"] == str((tmp_path / "checkpoints" / "000050" / "pretrained_model").resolve())
    (config.output_dir / EPISODES_FILE).write_text("{}\n")
    _check_settings(config)  # same checkpoint: resumes
    by_step = EvalConfig(policy_path=str(tmp_path / "checkpoints" / "000050" / "pretrained_model"),
                         output_dir=config.output_dir)  # fmt: skip
    _check_settings(by_step)  # the same checkpoint named by its step folder instead of `last`: resumes too

    last.unlink()  # training went on: the same path now names another checkpoint
    last.symlink_to("000100")
    with pytest.raises(ValueError, match=r"policy_resolved.*000050.*000100.*another --output-dir"):
        _check_settings(config)

    # A settings file written before `policy_resolved` was recorded is compared on what it holds.
    (config.output_dir / SETTINGS_FILE).write_text(
        json.dumps({k: v for k, v in saved.items() if k != "policy_resolved"})
    )
    _check_settings(config)


def test_policy_overrides_parse_as_json_values():
    from lerobot_saivla.cli import parse_overrides

    assert parse_overrides(["reanchor_tolerance=0", "restart_ema=false", "ema_alpha=0.5", "device=cpu"]) == {
        "reanchor_tolerance": 0,
        "restart_ema": False,
        "ema_alpha": 0.5,
        "device": "cpu",
    }
    with pytest.raises(SystemExit, match="NAME=VALUE"):
        parse_overrides(["ema_alpha"])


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


@pytest.fixture(scope="module")
def tiny_checkpoint(dataset, tmp_path_factory):
    return _checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), dataset, tmp_path_factory.mktemp("ck") / "saivla")


def test_a_policy_driver_builds_its_checkpoint_with_the_overrides(tiny_checkpoint):
    driver = PolicyDriver(tiny_checkpoint, "put_in_pot", (32, 32), policy_overrides={"entropy_cap": 1.0,
                                                                                     "ema_alpha": 0.5})  # fmt: skip
    assert driver.policy.executor.config.entropy_cap == 1.0 and driver.policy.executor.config.ema_alpha == 0.5
    with pytest.raises(ValueError, match="no field 'entropy_kap'"):
        PolicyDriver(tiny_checkpoint, "put_in_pot", (32, 32), policy_overrides={"entropy_kap": 1.0})


def _base(checkpoint, output) -> EvalConfig:
    return EvalConfig(policy_path=str(checkpoint), output_dir=output, suites={"put_in_pot": [1]}, runs=1,
                      episodes=1, batch_size=1, image_size=(32, 32), episode_length=12)  # fmt: skip


def test_two_point_ablation_of_the_cerebrum_interval_produces_its_table(tiny_checkpoint, tmp_path):
    from lerobot_saivla.eval.ablation import AblationConfig, run_ablation

    points = {"1": {"cerebrum_interval": 1}, "3": {"cerebrum_interval": 3}}
    report = run_ablation(
        AblationConfig(factor="N", base=_base(tiny_checkpoint, tmp_path), output_dir=tmp_path, points=points),
        progress=False,
    )
    rows = {row["value"]: row for row in report["rows"]}
    assert list(rows) == ["1", "3"] and report["stage"] == "inference"
    assert rows["1"]["f_fwd"] == rows["3"]["f_fwd"] == pytest.approx(5.0)
    assert rows["1"]["C_flops_per_s"] > rows["3"]["C_flops_per_s"]  # the Cerebrum amortizes over N chunks
    calls = {v: json.loads((tmp_path / v / "eval" / "results.json").read_text())["compute"]["latency"]["cerebrum"]
             for v in rows}  # fmt: skip
    assert calls["1"]["calls"] == 3 and calls["3"]["calls"] == 1  # 12 steps = 3 chunks of K = 4
    table = (tmp_path / "ablation_N.md").read_text()
    assert table.count("\n| 1 |") == 1 and table.count("\n| 3 |") == 1 and "SR_cn" in table
    assert (tmp_path / "ablation_N.png").stat().st_size > 0


def test_training_time_ablation_trains_each_point_with_lerobot_train(dataset, tmp_path):
    from lerobot_saivla.eval.ablation import AblationConfig, run_ablation

    flags = [
        f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in TINY_POLICY_OVERRIDES.items()
    ]
    train_args = ["--policy.type=saivla", "--policy.push_to_hub=false", "--dataset.repo_id=local/saivla_sim_tiny",
                  f"--dataset.root={dataset.root}", "--wandb.enable=false", "--steps=2", "--save_freq=2",
                  "--batch_size=2", "--num_workers=0", *flags]  # fmt: skip
    points = {"2": {"pons_num_context_tokens": 2}, "6": {"pons_num_context_tokens": 6}}
    config = AblationConfig(factor="Nc", base=_base("", tmp_path), output_dir=tmp_path, points=points,
                            train_args=train_args)  # fmt: skip
    report = run_ablation(config, progress=False)
    assert [row["value"] for row in report["rows"]] == ["2", "6"] and report["stage"] == "train"
    for value in ("2", "6"):
        saved = json.loads((tmp_path / value / "train/checkpoints/last/pretrained_model/config.json").read_text())
        assert saved["pons_num_context_tokens"] == int(value)
    assert (tmp_path / "ablation_Nc.md").exists()
    with pytest.raises(ValueError, match="give the lerobot-train arguments"):
        AblationConfig(factor="K", base=_base("", tmp_path), output_dir=tmp_path)


def test_evaluation_logs_a_rerun_recording(tiny_checkpoint, tmp_path):
    from rerun.experimental import RrdReader

    config = _base(tiny_checkpoint, tmp_path / "eval")
    config.rerun_path = tmp_path / "rollout.rrd"
    evaluate(config, progress=False)
    entities = set(RrdReader(str(config.rerun_path)).store().schema().entity_paths())
    prefix = "/episodes/put_in_pot_1_run0_seed0"
    assert f"{prefix}/main" in entities
    assert f"{prefix}/executed_delta/left_joint_1" in entities
    assert f"{prefix}/probabilities/right_gripper/plus" in entities
    assert {f"{prefix}/events/cerebrum", f"{prefix}/events/cerebellum"} <= entities
    # The sim dataset is calibrated, so ROIs are on: boxes on the main view, confidences, the executor's mode.
    assert {f"{prefix}/main/rois", f"{prefix}/roi_confidence/left", f"{prefix}/executor/conservative"} <= entities


def test_an_end_effector_checkpoints_rerun_recording_names_its_end_effector_dims(tmp_path):
    from rerun.experimental import RrdReader

    from lerobot_saivla.demo import SHIPPED_CHECKPOINT  # trained in the end-effector mode (14-D actions)

    config = EvalConfig(policy_path=str(SHIPPED_CHECKPOINT), output_dir=tmp_path / "eval", suites={"put_in_pot": [0]},
                        runs=1, episodes=1, batch_size=1, image_size=(64, 64), episode_length=6,
                        rerun_path=tmp_path / "rollout.rrd")  # fmt: skip
    evaluate(config, progress=False)
    entities = set(RrdReader(str(config.rerun_path)).store().schema().entity_paths())
    prefix = "/episodes/put_in_pot_0_run0_seed0"
    assert {f"{prefix}/executed_delta/left_x", f"{prefix}/executed_delta/right_rz"} <= entities
    assert f"{prefix}/probabilities/right_gripper/plus" in entities
    assert not any("_joint_" in entity for entity in entities)  # no joint names on end-effector dims


def test_every_inference_ablation_point_is_a_valid_executor_setting():
    from lerobot_saivla.eval.ablation import FACTORS
    from lerobot_saivla.modeling_saivla import executor_config

    for stage, points in FACTORS.values():
        for overrides in points.values() if stage == "inference" else ():
            config = SaiVLAConfig(**{"ema_alpha": 0.8, **overrides})  # as calibrated; unknown or invalid values raise
            settings = executor_config(config)
            for field, value in overrides.items():
                if hasattr(settings, field):  # an executor setting reaches the executor unchanged
                    assert getattr(settings, field) == value, (field, value)


def test_the_stability_off_point_builds_a_valid_executor(tiny_checkpoint, tmp_path):
    from lerobot_saivla.eval.ablation import STABILITY_OFF

    config = _base(tiny_checkpoint, tmp_path)
    config.policy_overrides = STABILITY_OFF
    results = evaluate(config, progress=False)
    assert results["policy_overrides"] == STABILITY_OFF and results["tasks"]["put_in_pot/1"]["runs"]


def test_the_ema_ablation_evaluates_each_alpha_with_its_own_executor(tiny_checkpoint, tmp_path):
    from lerobot_saivla.eval.ablation import AblationConfig, run_ablation

    config = AblationConfig(factor="ema", base=_base(tiny_checkpoint, tmp_path), output_dir=tmp_path,
                            values=["0.8", "0.0"])  # fmt: skip
    report = run_ablation(config, progress=False)
    assert [row["value"] for row in report["rows"]] == ["0.8", "0.0"] and report["stage"] == "inference"
    for value in ("0.8", "0.0"):
        results = json.loads((tmp_path / value / "eval" / "results.json").read_text())
        assert results["policy_overrides"] == {"ema_alpha": float(value)}
    assert (tmp_path / "ablation_ema.md").exists()


def test_the_decoding_ablation_cli_applies_the_base_override_to_every_point(tiny_checkpoint, tmp_path, capsys):
    """`saivla ablate --factor decoding --policy-override ...`: each point evaluates the checkpoint with the shared
    override and its own decoding, and the table reports the object task's progress next to success."""
    from lerobot_saivla.cli import main

    code = main(["ablate", "--factor", "decoding", "--policy-path", str(tiny_checkpoint), "--policy-override",
                 "ema_alpha=0.5", "--output-dir", str(tmp_path), "--tasks", "put_in_pot:1", "--runs", "1",
                 "--episodes", "1", "--batch-size", "1", "--image-size", "32", "32",
                 "--episode-length", "12"])  # fmt: skip
    assert code == 0
    report = json.loads((tmp_path / "ablation_decoding.json").read_text())
    assert [row["value"] for row in report["rows"]] == ["hysteresis", "sigma_delta"]
    for value in ("hysteresis", "sigma_delta"):
        results = json.loads((tmp_path / value / "eval" / "results.json").read_text())
        assert results["policy_overrides"] == {"ema_alpha": 0.5, "decoding": value}
    for row in report["rows"]:
        assert 0.0 < row["closest_approach"]["mean"] < 2.0  # metres: the hands' closest approach to the cube
        assert row["position_error"]["mean"] != row["position_error"]["mean"]  # NaN: put_in_pot has no target
    table = capsys.readouterr().out
    assert "closest approach cm" in table and table.count("\n| sigma_delta |") == 1
    hysteresis_row = next(line for line in table.splitlines() if line.startswith("| hysteresis |"))
    assert hysteresis_row.split(" | ")[3] == "–"  # no position error on put_in_pot
    code = main(["ablate", "--factor", "K", "--train-args=--steps=1", "--policy-override", "ema_alpha=0.5",
                 "--output-dir", str(tmp_path / "k")])  # fmt: skip
    assert code == 2 and "put the settings in --train-args" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()  # refused before training anything


def test_roi_visibility_is_rendered_only_where_the_policy_decodes_and_changes_nothing(
    tiny_checkpoint, monkeypatch, tmp_path
):
    """The occlusion term costs two extra renders: the runner asks for it on chunk-decode steps only, and the rollout
    is identical to one where the sim reports it on every step."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
    from lerobot_saivla.eval.probe import PolicyProbe
    from lerobot_saivla.eval.runner import load_policy, rollout_batch

    calls = []
    real = SaiVLABimanualEnv.hand_visibility
    monkeypatch.setattr(SaiVLABimanualEnv, "hand_visibility", lambda env: calls.append(1) or real(env))

    def rollout(every_step: bool) -> tuple[list[dict], int]:
        env_config = SaiVLABimanualEnvConfig(
            task="put_in_pot", task_ids=[1], observation_height=32, observation_width=32, episode_length=12,
            roi_visibility=every_step,
        )  # fmt: skip
        config = _base(tiny_checkpoint, tmp_path)
        policy, *processors = load_policy(config, env_config)
        assert policy.use_roi
        env = env_config.create_envs(2)["put_in_pot"][1]
        calls.clear()
        records = rollout_batch(env, policy, processors, [5, 6], PolicyProbe(policy), list(range(7)), 20,
                                roi_visibility=not every_step)  # fmt: skip
        env.close()
        return records, len(calls)

    every, every_calls = rollout(every_step=True)
    lazy, lazy_calls = rollout(every_step=False)
    chunks = 12 // policy_chunk(tiny_checkpoint)
    assert every_calls == 2 * (12 + 1)  # reset + every step, both envs
    assert lazy_calls == 2 * chunks  # one per decoded chunk and env
    assert lazy == every


def policy_chunk(checkpoint: Path) -> int:
    return int(json.loads((Path(checkpoint) / "config.json").read_text())["n_action_steps"])


def test_the_report_names_the_dimensions_the_safety_clip_holds_most():
    from lerobot_saivla.eval.runner import _clamp_lines, _clamps_per_dim

    def episode(limit_dim, rate):
        limits = [0.0] * 16
        limits[limit_dim] = rate
        return {"joint_limit_rate_per_dim": limits, "speed_limit_rate_per_dim": [0.005] * 16}

    clamps = _clamps_per_dim([episode(3, 0.2), episode(3, 0.1), episode(9, 0.04), {"success": False}])  # + an old one
    assert clamps["joint_limit_rate_per_dim"]["left_joint_4"] == pytest.approx(0.1)
    assert clamps["joint_limit_rate_per_dim"]["right_joint_2"] == pytest.approx(0.04 / 3)
    lines = _clamp_lines({"tasks": {"move_by_distance/2": {"summary": {"safety_clamps_per_dim": clamps}}}})
    assert lines[-1] == "| move_by_distance/2 | left_joint_4 10.0, right_joint_2 1.3 | – |"  # largest first, ≥ 1 %
    assert _clamp_lines({"tasks": {"put_in_pot/0": {"summary": {"safety_clamps_per_dim": {}}}}}) == []


def test_flops_per_sample_do_not_depend_on_the_batch_nor_include_the_instruction_encoding(tiny_checkpoint, tmp_path):
    """The probe counts a repeat of each role's first call: the frozen text encoder, which encodes an instruction
    once and memoises it, is neither charged to every forward nor divided by the batch size, so the Cerebellum's and
    the Cerebrum's per-sample FLOPs are the same at batch 1 and 3."""
    from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
    from lerobot_saivla.eval.flops import count_flops
    from lerobot_saivla.eval.probe import PolicyProbe
    from lerobot_saivla.eval.runner import load_policy, rollout_batch

    per_sample = {}
    for batch in (1, 3):
        env_config = SaiVLABimanualEnvConfig(task="put_in_pot", task_ids=[0], observation_height=32,
                                             observation_width=32, episode_length=8)  # fmt: skip
        policy, *processors = load_policy(_base(tiny_checkpoint, tmp_path), env_config)
        env = env_config.create_envs(batch)["put_in_pot"][0]
        probe = PolicyProbe(policy)
        rollout_batch(env, policy, processors, list(range(batch)), probe, list(range(batch)), 20)
        env.close()
        per_sample[batch] = dict(probe.flops_per_sample)
    for role in ("cerebrum", "cerebellum"):
        assert per_sample[1][role] > 0
        assert per_sample[3][role] == pytest.approx(per_sample[1][role], rel=1e-6), role
    instruction, _ = count_flops(policy.text_encoder._encode, ["put the cube in the pot"], "cpu")
    assert instruction > 0.1 * per_sample[1]["cerebellum"]  # large enough that charging it would have shown
