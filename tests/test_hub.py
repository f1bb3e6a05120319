"""Hub publishing and loading (no network): checkpoints load by repo id from a local Hugging Face cache snapshot
with HF_HUB_OFFLINE=1; pushes are checked up to the upload call (`tests.offline_hub`)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from huggingface_hub import ModelCard
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.checkpoint import PICKLE_SUFFIXES, CheckpointError, resolve_checkpoint
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
from lerobot_saivla.eval.runner import EvalConfig, load_policy
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from lerobot_saivla.roi import SaiVLAROIStep
from tests.offline_hub import capture_uploads, place_in_hf_cache, read_commits
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

REPO_ID = "someone/saivla-tiny"
BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
CHECKPOINT_FILES = {
    "config.json",
    "model.safetensors",
    "policy_preprocessor.json",
    "policy_preprocessor_step_4_normalizer_processor.safetensors",  # after saivla_roi (sim calibration)
    "policy_postprocessor.json",
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub") / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=16, image_size=(32, 32))
    return LeRobotDataset("local/saivla_sim_tiny", root=root, delta_timestamps={"action": [i / 20 for i in range(4)]})


def _checkpoint(dataset, directory: Path, seed: int) -> Path:
    return save_checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), dataset.meta, directory, seed)


@pytest.fixture(scope="module")
def hub(dataset, tmp_path_factory):
    """Two checkpoints in a local hub cache: seed 0 tagged `v1`, seed 1 on `main`."""
    root = tmp_path_factory.mktemp("hub")
    cache = root / "hf_cache"
    old, new = _checkpoint(dataset, root / "old", seed=0), _checkpoint(dataset, root / "new", seed=1)
    place_in_hf_cache(old, REPO_ID, cache, refs=("v1",))
    place_in_hf_cache(new, REPO_ID, cache, refs=("main",))
    return {"cache": cache, "old": old, "new": new}


@pytest.fixture
def offline_cache(hub, monkeypatch):
    import huggingface_hub.constants

    assert huggingface_hub.constants.HF_HUB_OFFLINE  # set by conftest before huggingface_hub was imported
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(hub["cache"]))
    return hub


def _observation(dataset, preprocessor) -> dict:
    frames = [dataset[i] for i in (0, 7)]
    batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
    batch["task"] = [f["task"] for f in frames]
    batch = preprocessor(batch)
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}


def _actions(policy, observation, steps: int = 6) -> torch.Tensor:
    policy.eval()
    policy.reset()
    torch.manual_seed(0)
    return torch.stack([policy.select_action(observation) for _ in range(steps)])


def _same_weights(a, b) -> bool:
    first, second = a.state_dict(), b.state_dict()
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


def _eval_style_load(path: str, revision: str | None = None):
    """`saivla eval`'s loading, which is lerobot-eval's (config from the path, the factory, processors from the path)
    plus the revision."""
    config = EvalConfig(policy_path=path, output_dir=Path("unused"), revision=revision)
    policy, preprocessor, postprocessor, _, _ = load_policy(config, SaiVLABimanualEnvConfig(task="put_in_pot"))
    return policy, preprocessor, postprocessor


def test_a_repo_id_loads_offline_from_the_hf_cache_and_acts_like_its_folder(offline_cache, dataset):
    folder_policy, preprocessor, _ = _eval_style_load(str(offline_cache["new"]))
    observation = _observation(dataset, preprocessor)
    expected = _actions(folder_policy, observation)

    by_id = SaiVLAPolicy.from_pretrained(REPO_ID)
    assert _same_weights(by_id, folder_policy)
    torch.testing.assert_close(_actions(by_id, observation), expected, atol=0, rtol=0)
    policy, hub_preprocessor, hub_postprocessor = _eval_style_load(REPO_ID)  # factory + processors by repo id
    assert (
        type(policy) is SaiVLAPolicy
        and _same_weights(policy, folder_policy)
        and policy.config.tokenizer_calibration == by_id.config.tokenizer_calibration
    )
    hub_observation = _observation(dataset, hub_preprocessor)
    for key, value in observation.items():
        if isinstance(value, torch.Tensor):
            torch.testing.assert_close(hub_observation[key], value, atol=0, rtol=0)  # same normalizer stats
    torch.testing.assert_close(_actions(policy, hub_observation), expected, atol=0, rtol=0)
    assert SaiVLAROIStep in [type(step) for step in hub_preprocessor.steps]  # our ROI step, from the registry
    assert type(hub_postprocessor.steps[0]).__name__ == "UnnormalizerProcessorStep"
    assert "cerebrum" in policy._frozen  # a live evaluation fetched the Cerebrum by its own id


def test_a_revision_selects_that_snapshot(offline_cache, dataset):
    folder_policy, preprocessor, _ = _eval_style_load(str(offline_cache["old"]))
    observation = _observation(dataset, preprocessor)
    expected = _actions(folder_policy, observation)
    tagged = SaiVLAPolicy.from_pretrained(REPO_ID, revision="v1")
    assert _same_weights(tagged, folder_policy)
    torch.testing.assert_close(_actions(tagged, observation), expected, atol=0, rtol=0)
    policy, _, _ = _eval_style_load(REPO_ID, revision="v1")
    assert _same_weights(policy, folder_policy)
    torch.testing.assert_close(_actions(policy, observation), expected, atol=0, rtol=0)
    assert not _same_weights(SaiVLAPolicy.from_pretrained(REPO_ID), folder_policy)  # main is the other snapshot


def test_missing_files_say_what_is_missing(offline_cache, tmp_path):
    with pytest.raises(CheckpointError, match="neither a local folder nor in the Hugging Face cache"):
        SaiVLAPolicy.from_pretrained("someone/not-downloaded")
    broken = tmp_path / "broken"
    shutil.copytree(offline_cache["new"], broken)
    (broken / "policy_postprocessor_step_0_unnormalizer_processor.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"lacks policy_postprocessor_step_0_unnormalizer_processor\.safetensors"):
        resolve_checkpoint(broken)
    with pytest.raises(FileNotFoundError, match=r"No checkpoint folder at .* not a Hub repo id"):
        _eval_style_load(str(tmp_path / "never_trained" / "pretrained_model"))  # a path, not a repo id
    (broken / "model.safetensors").rename(broken / "pytorch_model.bin")  # an old pickled checkpoint
    with pytest.raises(CheckpointError, match=r"lacks model\.safetensors\. It holds pickled files \(pytorch_model"):
        SaiVLAPolicy.from_pretrained(broken)


def test_tampered_configs_fail_clearly(offline_cache, tmp_path):
    def tampered(name: str, edit) -> Path:
        folder = tmp_path / name
        shutil.copytree(offline_cache["new"], folder)
        config = json.loads((folder / "config.json").read_text())
        edit(config)
        (folder / "config.json").write_text(json.dumps(config))
        return folder

    unknown = tampered("unknown", lambda c: c.update(type="not_a_policy"))
    with pytest.raises(Exception, match="not_a_policy"):
        PreTrainedConfig.from_pretrained(unknown)
    wider = tampered("wider", lambda c: c["output_features"]["action"].update(shape=[17]))
    with pytest.raises(ValueError, match="must have the action's width 17; got state width 16"):
        SaiVLAPolicy.from_pretrained(wider)
    resized = tampered("resized", lambda c: c.update(dim_model=48))
    with pytest.raises(ValueError, match=r"do not fit the architecture its config\.json describes.*size mismatch"):
        SaiVLAPolicy.from_pretrained(resized)
    remote = tampered("remote", lambda c: c.update(cerebrum_trust_remote_code=True))
    with pytest.raises(ValueError, match="cannot turn on remote code execution"):
        SaiVLAPolicy.from_pretrained(remote)
    # A user's own choice is kept in memory but never written into a checkpoint.
    config = SaiVLAConfig(**TINY_POLICY_OVERRIDES, cerebrum_trust_remote_code=True)
    config._save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["cerebrum_trust_remote_code"] is False
    assert config.cerebrum_trust_remote_code is True


def _card(path: Path) -> ModelCard:
    text = path.read_text()
    assert "{{" not in text and "{%" not in text  # no unrendered template markers
    return ModelCard(text)


def test_publish_cli_stages_and_uploads_exactly_the_repo_files(offline_cache, tmp_path):
    results = {
        "tasks": {"put_in_pot/0": {"summary": {
            "success": {"mean": 0.8, "std": 0.1, "n": 5}, "jitter": {"mean": 0.02, "std": 0.01, "n": 5},
            "jerk": {"mean": 3.0, "std": 1.0, "n": 5}, "sr_cn": {"mean": 0.4, "std": 0.05, "n": 5}}}},
        "compute": {"latency": {"cerebrum": {"median_ms_per_call": 12.5}, "cerebellum": {"median_ms_per_call": 3.25}}},
    }  # fmt: skip
    (tmp_path / "results.json").write_text(json.dumps(results))
    from lerobot_saivla.cli import main

    stage = tmp_path / "stage"
    arguments = [str(offline_cache["new"]), "--repo-id", "me/saivla-sim", "--eval-json", str(tmp_path / "results.json")]
    assert main(["publish", *arguments, "--stage-dir", str(stage)]) == 0
    expected = CHECKPOINT_FILES | {"README.md", "eval_results.json"}
    assert {p.name for p in stage.iterdir()} == expected
    with capture_uploads(tmp_path / "capture"):
        assert main(["publish", *arguments, "--branch", "v2"]) == 0
    (commit,) = read_commits(tmp_path / "capture")
    assert commit["repo_id"] == "me/saivla-sim" and commit["revision"] == "v2" and set(commit["files"]) == expected
    uploaded = tmp_path / "capture" / "0"
    card = _card(uploaded / "README.md")
    assert {"lerobot", "saivla", "robotics"} <= set(card.data.tags) and card.data.library_name == "lerobot"
    assert "| put_in_pot/0 | 80.0 ± 10.0 | 0.020 ± 0.010 | 3.0 ± 1.0 | 12.5 / 3.2 | 0.400 ± 0.050 |" in card.text
    assert 'from_pretrained("me/saivla-sim")' in card.text
    assert json.loads((uploaded / "config.json").read_text())["repo_id"] == "me/saivla-sim"

    # A published folder loads like the original.
    assert _same_weights(SaiVLAPolicy.from_pretrained(uploaded), SaiVLAPolicy.from_pretrained(offline_cache["new"]))
    (tmp_path / "pickled").mkdir()
    shutil.copytree(offline_cache["new"], tmp_path / "pickled", dirs_exist_ok=True)
    torch.save({}, tmp_path / "pickled" / "optimizer.pt")
    assert main(["publish", str(tmp_path / "pickled"), "--repo-id", "me/x", "--stage-dir", str(tmp_path / "s2")]) == 2


@pytest.mark.integration
def test_lerobot_train_push_to_hub_sends_model_processors_and_our_card(tmp_path):
    root = tmp_path / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=16, image_size=(32, 32))
    tiny = {k: v for k, v in TINY_POLICY_OVERRIDES.items() if k != "device"}
    arguments = [f"--policy.{k}={list(v) if isinstance(v, tuple) else v}".replace(" ", "") for k, v in tiny.items()]
    capture = tmp_path / "capture"
    result = subprocess.run(
        [sys.executable, "-m", "tests.offline_hub", str(capture), "lerobot-train", "--policy.type=saivla",
         "--policy.device=cpu", "--policy.push_to_hub=true", "--policy.repo_id=me/saivla-pushed",
         "--policy.tags=[sim]", "--dataset.repo_id=local/saivla_sim_tiny", f"--dataset.root={root}",
         f"--output_dir={tmp_path / 'outputs'}", "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2",
         "--log_freq=1", "--wandb.enable=false", *arguments],
        capture_output=True, text=True, timeout=900, cwd=REPO,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    commits = read_commits(capture)
    assert [c["repo_id"] for c in commits] == ["me/saivla-pushed"] * 3  # policy, preprocessor, postprocessor
    files = set().union(*(c["files"] for c in commits))
    assert files == CHECKPOINT_FILES | {"README.md", "train_config.json"}
    assert not any(name.endswith(PICKLE_SUFFIXES) for name in files)  # safetensors only
    card = _card(capture / "0" / "README.md")
    metadata = yaml.safe_load(str(card).split("---")[1])
    assert metadata["library_name"] == "lerobot" and metadata["datasets"] == "local/saivla_sim_tiny"
    assert {"lerobot", "saivla", "robotics", "sim"} <= set(metadata["tags"])
    assert "lerobot-train --policy.type=saivla" in card.text and "--policy.repo_id=me/saivla-pushed" in card.text
    assert "K = 4 steps × D = 16 dims" in card.text
    # The pushed files are a complete checkpoint.
    pushed = tmp_path / "pushed"
    for commit in commits:
        shutil.copytree(capture / str(commit["dir"]), pushed, dirs_exist_ok=True)
    assert resolve_checkpoint(pushed) == pushed
    config = json.loads((pushed / "config.json").read_text())
    assert config["tokenizer_calibration"]["step"] and config["roi_calibration"]["K"]  # decodes and crops the same
    assert SaiVLAPolicy.from_pretrained(pushed).config.repo_id == "me/saivla-pushed"


def test_a_cerebrum_with_only_pickled_weights_is_refused_not_unpickled(tmp_path):
    from safetensors.torch import load_file

    from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID
    from lerobot_saivla.cerebrum.model import CerebrumLoadError, FrozenCerebrum, resolve_model_path

    pickled = tmp_path / "pickled_vlm"
    shutil.copytree(resolve_model_path(EMBEDDED_CEREBRUM_ID), pickled)
    torch.save(load_file(pickled / "model.safetensors"), pickled / "pytorch_model.bin")
    (pickled / "model.safetensors").unlink()
    with pytest.raises(CerebrumLoadError, match=r"no file named model\.safetensors"):
        FrozenCerebrum(str(pickled), image_size=(64, 64))
