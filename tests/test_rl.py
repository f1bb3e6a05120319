"""Cerebellum-only RL (paper Appendix): a few iterations on a tiny checkpoint change only the Cerebellum (the Pons
and the frozen parts bit-identical) and save checkpoints that load like any other."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from lerobot_saivla.rl import CerebellumRL, RLConfig, decision_log_probs, kl_to_reference
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("rl") / "dataset"
    make_sim_dataset(root, suite="move_by_distance", task_id=0, num_episodes=1, episode_length=16, image_size=(32, 32))
    dataset = LeRobotDataset("local/saivla_sim_tiny", root=root)
    torch.manual_seed(0)
    policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES), ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    directory = root.parent / "bc"
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(directory)
    return directory


def _state(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _config(checkpoint, output, **overrides) -> RLConfig:
    fields = dict(policy_path=str(checkpoint), output_dir=output, task_ids=[0], iterations=2, num_envs=2, chunks=2,
                  image_size=(32, 32), learning_rate=1e-2, save_every=1)  # fmt: skip
    return RLConfig(**{**fields, **overrides})


def test_rl_changes_only_the_cerebellum_and_saves_loadable_checkpoints(checkpoint, tmp_path):
    from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
    from lerobot_saivla.eval.runner import EvalConfig, load_policy

    trainer = CerebellumRL(_config(checkpoint, tmp_path / "rl"))
    policy = trainer.policy
    # the executor rollout samples the head's class frequencies: softmax(o / τ) with the class weights divided out
    raw = torch.randn(2, 3, policy.action_dim, 3)
    frequencies = torch.softmax(raw / trainer.temperature, -1) / policy.class_weights
    sharpened = frequencies ** (1 / trainer.config.exploration_temperature)  # 0.5 by default: squared
    torch.testing.assert_close(torch.softmax(trainer.exploration_logits(raw), -1), sharpened / sharpened.sum(-1, True))
    assert policy.use_roi  # the sim dataset is calibrated: ROIs (and the sim's occlusion term) are in the loop
    pons, cerebellum = _state(policy.pons), _state(policy.cerebellum)
    text = _state(policy.text_encoder)
    log = trainer.run(progress=False)

    assert [entry["iteration"] for entry in log] == [0, 1]
    assert all(np.isfinite(entry["loss"]) and entry["kl"] >= 0 for entry in log)
    assert all(0.0 <= entry["success"] <= 1.0 and entry["jitter"] >= 0 and entry["jerk"] >= 0 for entry in log)
    for key, value in _state(policy.pons).items():
        assert torch.equal(value, pons[key]), key  # the Pons is untouched, bit for bit
    for key, value in _state(policy.text_encoder).items():
        assert torch.equal(value, text[key]), key
    assert "cerebrum" not in dict(policy.named_parameters())  # the Cerebrum is outside the module tree (frozen)
    assert any(not torch.equal(value, cerebellum[key]) for key, value in _state(policy.cerebellum).items())
    assert log[-1]["kl"] > 0  # moved away from the BC policy, and the penalty sees it
    lines = (tmp_path / "rl" / "rl_log.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [0, 1]
    assert (tmp_path / "rl" / "rl_curves.png").stat().st_size > 0

    saved = tmp_path / "rl" / "checkpoints" / "000002" / "pretrained_model"
    loaded = SaiVLAPolicy.from_pretrained(saved)
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    evaluated, *_ = load_policy(EvalConfig(policy_path=str(saved), output_dir=tmp_path / "unused"),
                                SaiVLABimanualEnvConfig(task="move_by_distance"))  # fmt: skip
    assert torch.equal(evaluated.cerebellum.head.proj.weight, policy.cerebellum.head.proj.weight)
    original = SaiVLAPolicy.from_pretrained(checkpoint)
    for key, value in original.pons.state_dict().items():
        assert torch.equal(loaded.pons.state_dict()[key], value), key


def test_an_interrupted_run_resumes_from_its_last_checkpoint(checkpoint, tmp_path):
    first = CerebellumRL(_config(checkpoint, tmp_path / "rl", iterations=1))
    (entry,) = first.run(progress=False)
    after_one = _state(first.policy.cerebellum)
    second = CerebellumRL(_config(checkpoint, tmp_path / "rl", iterations=2))  # e.g. after a kill
    assert second._resume() == [entry]
    for key, value in _state(second.policy.cerebellum).items():
        assert torch.equal(value, after_one[key]), key  # continues from the saved weights, not the BC ones
    log = second.run(progress=False)
    assert [e["iteration"] for e in log] == [0, 1] and log[0] == entry  # iteration 0 kept, 1 computed now
    assert sorted(p.name for p in (tmp_path / "rl" / "checkpoints").iterdir()) == ["000001", "000002"]


def test_head_only_rl_changes_only_the_paracat_head(checkpoint, tmp_path):
    trainer = CerebellumRL(_config(checkpoint, tmp_path / "rl", head_only=True, iterations=1, rollout="integrate"))
    before = _state(trainer.policy.cerebellum)
    trainer.run(progress=False)
    changed = {k for k, v in _state(trainer.policy.cerebellum).items() if not torch.equal(v, before[k])}
    assert changed and all(key.startswith("head.") for key in changed)


@pytest.mark.parametrize("action_mode", ["joint", "end_effector"])
def test_rl_feeds_the_environment_state_to_a_checkpoint_that_reads_it(tmp_path, action_mode):
    """A BC checkpoint trained with the privileged object pose (`--environment-state` data) is fine-tuned in envs
    that report it; the token's projection is part of the Cerebellum and trains with it. An end-effector checkpoint
    (the campaign's action mode) acts in end-effector envs; its rewards are measured on the accepted joint targets
    and its compute term is the counted GFLOP of the forwards (deterministic)."""
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path / "dataset"
    generate_dataset(GeneratorConfig(root=root, tasks={"move_by_distance": [0]}, episodes_per_task=1,
                                     image_size=(32, 32), video=False, workers=1, environment_state=True,
                                     action_mode=action_mode))  # fmt: skip
    dataset = LeRobotDataset("local/saivla_bimanual", root=root)
    torch.manual_seed(0)
    policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES), ds_meta=dataset.meta)
    assert policy.env_state_dim == 10
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(tmp_path / "bc")
    trainer = CerebellumRL(_config(tmp_path / "bc", tmp_path / "rl", iterations=1, chunks=3, reward_compute=0.5))
    assert trainer.environment_state and trainer.action_mode == action_mode
    before = trainer.policy.cerebellum.env_state_projection.weight.detach().clone()
    (entry,) = trainer.run(progress=False)
    assert np.isfinite(entry["loss"])
    assert not torch.equal(trainer.policy.cerebellum.env_state_projection.weight, before)
    flops = trainer.gflop_per_sample
    assert flops["cerebellum"] > 0 and flops["cerebrum"] > 0
    # chunks 0 and 2 of 3 run the Cerebrum (N = 2 in the tiny preset), every chunk the Cerebellum
    interval = int(trainer.policy.config.cerebrum_interval)
    ran = [c % interval == 0 for c in range(3)]
    expected = -0.5 * np.mean([flops["cerebellum"] + flops["cerebrum"] * r for r in ran])
    assert entry["reward_compute"] == pytest.approx(expected)
    assert entry["jerk"] >= 0 and 0 <= entry["jitter"] <= 1


def test_factorised_log_probs_and_kl():
    logits = torch.randn(2, 3, 4, 3)
    decisions = torch.randint(0, 3, (2, 3, 4))
    expected = torch.log_softmax(logits, -1)[torch.arange(2)[:, None, None], torch.arange(3)[None, :, None],
                                             torch.arange(4)[None, None, :], decisions]  # fmt: skip
    torch.testing.assert_close(decision_log_probs(logits, decisions), expected)
    assert torch.allclose(kl_to_reference(logits, logits), torch.zeros(2), atol=1e-6)
    assert (kl_to_reference(logits, torch.zeros_like(logits)) > 0).all()
    with pytest.raises(ValueError, match="clip"):
        RLConfig(policy_path="x", output_dir="y", clip=1.5)


def test_the_rl_command_reports_its_iterations_not_its_log_rows(checkpoint, tmp_path, capsys):
    """`saivla rl` on two tasks for one iteration (one env: no update, which it says): one iteration of two task
    rollouts, its checkpoint written with its provenance."""
    import shutil

    from lerobot_saivla.cli import main

    source, output = tmp_path / "bc", tmp_path / "rl_cli"
    shutil.copytree(checkpoint, source)
    (source / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "local/saivla_sim_tiny"}}))
    code = main(["rl", "--policy-path", str(source), "--output-dir", str(output), "--task-ids", "0", "1",
                 "--iterations", "1", "--num-envs", "1", "--chunks", "2", "--image-size", "32", "32"])  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "RL done: 1 iterations (2 task rollouts); last rollout (task 1)" in printed and "KL – (no update)" in printed
    saved = output / "checkpoints" / "000001" / "pretrained_model"
    assert (saved / "model.safetensors").is_file()
    # How it was made travels with it: the BC run's train_config.json and this run's settings (no machine path).
    assert (saved / "train_config.json").read_bytes() == (source / "train_config.json").read_bytes()
    settings = json.loads((saved / "rl_config.json").read_text())
    assert settings["policy_path"] == str(source) and settings["task_ids"] == [0, 1] and "output_dir" not in settings


def test_rl_names_the_inference_only_options_it_does_not_roll_out_with():
    """The shipped checkpoint holds the goal and carries the object in the hand at evaluation (`select_action`);
    RL's rollouts and updates recompute chunks from stored batches, so `saivla rl` names what it leaves out."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_saivla.demo import SHIPPED_CHECKPOINT
    from lerobot_saivla.rl import inference_only_options

    shipped = PreTrainedConfig.from_pretrained(SHIPPED_CHECKPOINT)
    assert inference_only_options(shipped) == ["estimator_goal_hold_chunks=1", "estimator_track_object_in_hand=true"]
    shipped.estimator_goal_hold_chunks, shipped.estimator_track_object_in_hand = 0, False
    assert inference_only_options(shipped) == []
