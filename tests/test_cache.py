"""Stage-A Cerebrum feature cache and Stage-B training on it (paper §Feature Caching, Appendix "Cache Schema")."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.cache.build import build_cache
from lerobot_saivla.cache.store import CacheError, CacheReader, merge_shards, read_manifest, write_manifest
from lerobot_saivla.cache.validate import validate_cache
from lerobot_saivla.cerebrum import FrozenCerebrum
from lerobot_saivla.cerebrum.prompts import prompt_fields_for
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_CEREBRUM_IMAGE_SIZE, TINY_POLICY_OVERRIDES

REPO_ID = "local/saivla_sim_tiny"
SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
FP16_ATOL = 2e-3  # cached and live features are both float16; batching changes the float32 sums slightly


def _config(**overrides) -> SaiVLAConfig:
    return SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides})


def _batch(dataset, preprocessor, indices) -> dict:
    frames = [dataset[i] for i in indices]
    batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
    batch["task"] = [f["task"] for f in frames]
    return preprocessor(batch)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache") / "dataset"
    make_sim_dataset(root, suite="move_by_distance", task_id=2, num_episodes=3, episode_length=20, image_size=(32, 32))
    return root


@pytest.fixture(scope="module")
def cache_dir(sim_root, tmp_path_factory):
    output = tmp_path_factory.mktemp("cache") / "features"
    build_cache(_config(), sim_root, output, repo_id=REPO_ID, variants=2, batch_size=4, progress=False)
    return output


def test_manifest_has_the_appendix_schema_and_cadence(cache_dir, sim_root):
    manifest = read_manifest(cache_dir / "manifest.json")
    for key in ("version_hash", "dataset_id", "task_id", "big_brain_id", "tokenizer_id", "prompt_id", "prompt_hash",
                "layers", "Nc", "d", "K_chunk", "camera_calib", "roi_meta", "timestamp", "checksum"):  # fmt: skip
        assert key in manifest, key
    assert manifest["layers"] == [1, 4, 6] and manifest["d"] == 64 and manifest["Nc"] == 4 and manifest["K_chunk"] == 4
    assert manifest["camera_calib"]["main"]["width"] == 32  # filled from the dataset's meta/saivla.json
    # roi_meta: exactly the training preprocessor's saivla_roi step, and the boxes it computes at the call frames.
    from lerobot_saivla.roi import ROI_BOXES_KEY, SaiVLAROIStep

    dataset = LeRobotDataset(REPO_ID, root=sim_root)
    policy = make_policy(_config(), ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    (step,) = [s for s in preprocessor.steps if isinstance(s, SaiVLAROIStep)]
    assert manifest["roi_meta"] == json.loads(json.dumps(step.roi_meta()))
    entry = manifest["episodes"]["1"]
    arrays = np.load(cache_dir / entry["file"])
    assert arrays["roi_boxes"].shape == (3, 2, 4) and arrays["roi_confidence"].shape == (3, 2)
    frame = dataset[entry["from_index"] + 8]  # the second call frame
    out = step.observation({"observation.images.main": frame["observation.images.main"][None],
                            "observation.state": frame["observation.state"][None]})  # fmt: skip
    np.testing.assert_allclose(arrays["roi_boxes"][1], out[ROI_BOXES_KEY][0].numpy(), rtol=1e-5)
    assert manifest["dependencies"]["torch"] == torch.__version__.split("+")[0] or manifest["dependencies"]["torch"]
    # One Cerebrum call every N = 2 chunks of K = 4 steps: frames 0, 8, 16 of each 20-frame episode.
    assert [e["call_frames"] for e in manifest["episodes"].values()] == [[0, 8, 16]] * 3
    assert manifest["prompt_table"]["move the red cube forward by 10 cm"]["constraints"]  # JSON fields from meta
    assert validate_cache(cache_dir) == []


def test_cached_features_equal_live_features_with_the_policys_staleness(cache_dir, sim_root):
    dataset = LeRobotDataset(REPO_ID, root=sim_root)
    reader = CacheReader(cache_dir)
    cerebrum = FrozenCerebrum("embedded:tiny-qwen3-vl", image_size=TINY_CEREBRUM_IMAGE_SIZE)
    table = reader.manifest["prompt_table"]
    frames = [0, 8, 21, 39, 56]  # episode 0 call 0 / call 1, episode 1 frame 1, episode 1 frame 19, episode 2
    calls = [0, 8, 20, 36, 56]  # the latest Cerebrum call at or before each frame (global index)
    cached, cached_mask = reader.features(torch.tensor(frames))
    samples = [dataset[i] for i in calls]
    live = cerebrum(
        torch.stack([s["observation.images.main"] for s in samples]),
        [prompt_fields_for(s["task"], table) for s in samples],
    )
    assert cached[0].dtype == live.hidden_states[0].dtype == torch.float16  # the live path casts to the cache dtype
    for b in range(len(frames)):
        for layer in range(3):
            want = live.hidden_states[layer][b][live.attention_mask[b]].float()
            got = cached[layer][b][cached_mask[b]].float()
            torch.testing.assert_close(got, want, atol=FP16_ATOL, rtol=1e-2)


def test_the_reader_lru_is_bounded_by_episodes_and_bytes_and_serves_the_same_features(cache_dir):
    frames = torch.tensor([0, 21, 56, 8, 39])  # episodes 0, 1, 2, 0, 1
    full = CacheReader(cache_dir)
    features, mask = full.features(frames)
    assert len(full._loaded) == 3  # the default holds the whole (3-episode) cache
    one_episode = sum(a.nbytes for a in full._loaded[0].values())
    for reader in (CacheReader(cache_dir, max_episodes=2), CacheReader(cache_dir, max_bytes=one_episode + 1)):
        got, got_mask = reader.features(frames)
        assert torch.equal(got_mask, mask) and all(torch.equal(a, b) for a, b in zip(got, features, strict=True))
        assert len(reader._loaded) == (2 if reader.max_episodes == 2 else 1)
        assert reader._loaded_bytes == sum(a.nbytes for arrays in reader._loaded.values() for a in arrays.values())
    tiny = CacheReader(cache_dir, max_bytes=1)  # below one episode: the one in use stays
    assert torch.equal(tiny.features(frames)[1], mask) and len(tiny._loaded) == 1


def test_stage_b_trains_from_the_cache_without_the_vlm_and_matches_the_live_policy(cache_dir, sim_root):
    dataset = LeRobotDataset(REPO_ID, root=sim_root, delta_timestamps={"action": [i / 20 for i in range(4)]})
    torch.manual_seed(0)
    policy = make_policy(_config(cerebrum_cache=str(cache_dir)), ds_meta=dataset.meta)
    assert policy.config.prompt_fields == read_manifest(cache_dir / "manifest.json")["prompt_table"]
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    batch = _batch(dataset, preprocessor, (3, 12, 25, 47))
    assert "index" in batch  # LeRobot's preprocessor keeps the global frame index
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    policy.train()
    for _ in range(2):
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    assert "cerebrum" not in policy._frozen and policy.cerebrum_calls == 0  # the VLM was never built
    policy.eval()
    # Same inputs: the frames at Cerebrum calls, where the cache's staleness is zero.
    eval_batch = _batch(dataset, preprocessor, (0, 8, 20, 40))
    with_cache = policy.predict_action_chunk(eval_batch)
    assert policy.cache is not None
    policy.use_cache(False)  # the live Cerebrum on the same frames
    live = policy.predict_action_chunk(eval_batch)
    assert policy.cache is None and policy.cerebrum_calls == 1
    torch.testing.assert_close(with_cache, live, atol=1e-5, rtol=0)


def test_training_refuses_a_cache_built_for_another_prompt_template(cache_dir, sim_root):
    dataset = LeRobotDataset(REPO_ID, root=sim_root, delta_timestamps={"action": [i / 20 for i in range(4)]})
    concise = make_policy(_config(cerebrum_cache=str(cache_dir), prompt_template="concise"), ds_meta=dataset.meta)
    with pytest.raises(CacheError, match=r"(?s)another Cerebrum configuration.*prompt_id: cache has 'json-v1'"):
        concise.use_cache()
    other_layers = make_policy(
        _config(cerebrum_cache=str(cache_dir), cerebrum_layer_indices=[2, 5]), ds_meta=dataset.meta
    )
    preprocessor, _ = make_pre_post_processors(other_layers.config, dataset_stats=dataset.meta.stats)
    with pytest.raises(CacheError, match="layers: cache has"):  # the first training batch opens the cache
        other_layers.forward(_batch(dataset, preprocessor, (0, 8)))


def test_validator_names_every_corrupted_file(cache_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(cache_dir, broken)
    manifest = read_manifest(broken / "manifest.json")
    files = {key: broken / entry["file"] for key, entry in manifest["episodes"].items()}
    data = bytearray(files["0"].read_bytes())  # a flipped byte
    data[len(data) // 2] ^= 0xFF
    files["0"].write_bytes(bytes(data))
    files["1"].write_bytes(files["1"].read_bytes()[:1000])  # a truncated file
    with np.load(files["2"]) as npz:  # a NaN, with a matching checksum so that only the NaN check can catch it
        arrays = {k: npz[k] for k in npz.files}
    arrays["layer_1"][0, 0, 0, 0] = np.nan
    np.savez(files["2"], **arrays)
    from lerobot_saivla.cache.store import sha256_file

    manifest["episodes"]["2"]["sha256"] = sha256_file(files["2"])
    write_manifest(broken / "manifest.json", manifest)
    problems = validate_cache(broken)
    text = "\n".join(problems)
    assert "episodes/episode_000000.npz: checksum mismatch" in text
    assert "episodes/episode_000001.npz: unreadable" in text
    assert "episodes/episode_000002.npz: layer_1 contains NaN or inf" in text
    manifest["identity"]["prompt_hash"] = "0" * 64  # a changed prompt template behind the cache's back
    (broken / "manifest.json").write_text(json.dumps(manifest))
    problems = validate_cache(broken)
    assert any("manifest checksum mismatch" in p for p in problems)
    assert any("version_hash does not match its identity" in p for p in problems)
    result = subprocess.run([SAIVLA, "cache", "validate", str(broken)], capture_output=True, text=True, env=ENV)
    assert result.returncode == 1 and "episode_000001.npz" in result.stderr


def test_two_shards_and_a_merge_equal_one_unsharded_run(cache_dir, sim_root, tmp_path):
    sharded = tmp_path / "sharded"
    for index in range(2):
        part = build_cache(_config(), sim_root, sharded, repo_id=REPO_ID, num_shards=2, shard_index=index,
                           batch_size=4, progress=False)  # fmt: skip
        assert part["complete"] and part["shard"] == {"index": index, "count": 2}
    with pytest.raises(CacheError, match="incomplete"):
        CacheReader(sharded)  # no manifest.json before the merge
    merged = merge_shards(sharded)
    single = read_manifest(cache_dir / "manifest.json")
    assert merged["version_hash"] == single["version_hash"]
    strip = ("timestamp",)
    assert {k: {f: v for f, v in e.items() if f not in strip} for k, e in merged["episodes"].items()} == {
        k: {f: v for f, v in e.items() if f not in strip} for k, e in single["episodes"].items()
    }  # same files, bit for bit (sha256), same calls and token counts
    assert validate_cache(sharded) == []
    (sharded / "manifest.shard-001-of-002.json").unlink()
    with pytest.raises(CacheError, match=r"expected shards 0..1, found \[0\]"):
        merge_shards(sharded)


@pytest.mark.integration
def test_a_killed_build_resumes_and_recomputes_only_unfinished_episodes(tmp_path):
    root = tmp_path / "dataset"
    make_sim_dataset(root, suite="move_by_distance", task_id=0, num_episodes=6, episode_length=16, image_size=(32, 32))
    config = tmp_path / "policy.json"
    config.write_text(json.dumps({"policy": {**TINY_POLICY_OVERRIDES, "cerebrum_image_size": [64, 64]}}))
    output = tmp_path / "features"
    command = [SAIVLA, "cache", "build", "--dataset-root", str(root), "--repo-id", REPO_ID, "--output", str(output),
               "--config", str(config), "--every-frame", "--batch-size", "4"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    deadline = time.time() + 300
    while time.time() < deadline and process.poll() is None:
        manifest = output / "manifest.json"
        if manifest.exists() and len(json.loads(manifest.read_text())["episodes"]) >= 2:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    done = read_manifest(output / "manifest.json")["episodes"]
    assert 2 <= len(done) < 6, "the build finished before it could be killed; make the episodes longer"
    stamps = {key: (output / entry["file"]).stat().st_mtime_ns for key, entry in done.items()}
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    final = read_manifest(output / "manifest.json")
    assert final["complete"] and len(final["episodes"]) == 6
    for key, stamp in stamps.items():  # finished episodes were not recomputed
        assert (output / final["episodes"][key]["file"]).stat().st_mtime_ns == stamp
    assert validate_cache(output) == []
    assert not list(output.glob("episodes/.*.tmp"))  # no temp file left behind by the kill is used


@pytest.mark.integration
def test_lerobot_train_uses_the_cache_with_workers_and_never_loads_the_vlm(sim_root, tmp_path):
    # A Cerebrum whose weights are gone after Stage A: Stage B must not need them.
    model = tmp_path / "cerebrum"
    from lerobot_saivla.cerebrum.embedded import embedded_cerebrum_dir

    shutil.copytree(embedded_cerebrum_dir(), model)
    config = _config(cerebrum_model_id=str(model))
    output = tmp_path / "features"
    build_cache(config, sim_root, output, repo_id=REPO_ID, progress=False)
    for weights in model.glob("*.safetensors"):
        weights.unlink()
    flags = []
    for key, value in {**TINY_POLICY_OVERRIDES, "cerebrum_model_id": str(model)}.items():
        flags.append(f"--policy.{key}={json.dumps(list(value)) if isinstance(value, tuple) else value}")
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=saivla", "--policy.push_to_hub=false",
         f"--policy.cerebrum_cache={output}", f"--dataset.repo_id={REPO_ID}", f"--dataset.root={sim_root}",
         f"--output_dir={tmp_path / 'train'}", "--wandb.enable=false", "--steps=3", "--batch_size=4",
         "--num_workers=2", "--log_freq=1", "--save_checkpoint=false", *flags],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert "step:3" in result.stdout + result.stderr


@pytest.mark.integration
def test_stage_b_runs_under_accelerate_launch(cache_dir, sim_root, tmp_path):
    flags = [
        f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in TINY_POLICY_OVERRIDES.items()
    ]
    result = subprocess.run(
        [str(Path(sys.executable).parent / "accelerate"), "launch", "--cpu", "--num_processes=1", "--num_machines=1",
         "--mixed_precision=no", "--dynamo_backend=no", "-m", "lerobot.scripts.lerobot_train", "--policy.type=saivla",
         "--policy.push_to_hub=false", f"--policy.cerebrum_cache={cache_dir}", f"--dataset.repo_id={REPO_ID}",
         f"--dataset.root={sim_root}", f"--output_dir={tmp_path / 'train'}", "--wandb.enable=false", "--steps=2",
         "--batch_size=2", "--num_workers=0", "--log_freq=1", "--save_checkpoint=false", *flags],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert "step:2" in result.stdout + result.stderr


def test_a_checkpoint_trained_on_a_cache_evaluates_where_the_cache_is_absent(cache_dir, sim_root, tmp_path):
    dataset = LeRobotDataset(REPO_ID, root=sim_root, delta_timestamps={"action": [i / 20 for i in range(4)]})
    moved = tmp_path / "features"
    shutil.copytree(cache_dir, moved)
    policy = make_policy(_config(cerebrum_cache=str(moved)), ds_meta=dataset.meta)
    policy.save_pretrained(tmp_path / "checkpoint")
    shutil.rmtree(moved)  # another machine: the cache is not there
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    loaded = SaiVLAPolicy.from_pretrained(tmp_path / "checkpoint")
    preprocessor, _ = make_pre_post_processors(loaded.config, dataset_stats=dataset.meta.stats)
    batch = _batch(dataset, preprocessor, (0, 8))
    loaded.eval()
    assert loaded.predict_action_chunk(batch).shape == (2, 4, 16)  # the live Cerebrum serves evaluation
    loaded.train()
    with pytest.raises(CacheError, match="No cache manifest"):  # training on frames needs the cache
        loaded.forward(batch)


def test_a_cache_trained_checkpoint_from_the_hub_evaluates_on_the_cache_without_the_cerebrum(
    cache_dir, sim_root, tmp_path, monkeypatch
):
    import huggingface_hub.constants

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy
    from tests.offline_hub import place_in_hf_cache

    dataset = LeRobotDataset(REPO_ID, root=sim_root, delta_timestamps={"action": [i / 20 for i in range(4)]})
    torch.manual_seed(0)
    policy = make_policy(_config(cerebrum_cache=str(cache_dir)), ds_meta=dataset.meta)
    policy.save_pretrained(tmp_path / "checkpoint")
    place_in_hf_cache(tmp_path / "checkpoint", "someone/saivla-cached", tmp_path / "hf_cache")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hf_cache"))

    loaded = SaiVLAPolicy.from_pretrained("someone/saivla-cached")  # offline, from the snapshot
    preprocessor, _ = make_pre_post_processors(loaded.config, dataset_stats=dataset.meta.stats)
    batch = _batch(dataset, preprocessor, (0, 8, 20))
    policy.eval()
    torch.testing.assert_close(loaded.predict_action_chunk(batch), policy.predict_action_chunk(batch), atol=0, rtol=0)
    assert "cerebrum" not in loaded._frozen and loaded.cerebrum_calls == 0  # only the Cerebellum was needed
    card = loaded.generate_model_card(REPO_ID, "saivla", None, None)  # the card names the cache it was trained on
    manifest = read_manifest(cache_dir / "manifest.json")
    assert f"version hash `{manifest['version_hash']}` over `{REPO_ID}`" in card.text


def test_cache_viewer_writes_a_png_of_random_samples(cache_dir, tmp_path):
    result = subprocess.run(
        [SAIVLA, "cache", "view", str(cache_dir), "--output", str(tmp_path / "samples.png"), "--samples", "2"],
        capture_output=True, text=True, timeout=300, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    png = (tmp_path / "samples.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_the_reader_refuses_a_swapped_or_truncated_file_naming_it(cache_dir, sim_root, tmp_path):
    """A file replaced by another episode's valid one (same arrays, another episode's features) or cut short is
    refused on first read, with the file and the rebuild command; rerunning the build repairs it (issue: crash
    safety, item 3)."""
    swapped = tmp_path / "swapped"
    shutil.copytree(cache_dir, swapped)
    files = sorted((swapped / "episodes").glob("*.npz"))
    shutil.copyfile(files[1], files[0])  # episode 1's valid file where episode 0's was
    reader = CacheReader(swapped)
    with pytest.raises(CacheError, match=r"episode_000000\.npz has SHA-256 .* replaced or damaged.*saivla cache build"):
        reader.features(torch.tensor([0]))
    assert reader.features(torch.tensor([25]))[1].any()  # the untouched episode 1 still reads
    files[1].write_bytes(files[1].read_bytes()[:1000])
    with pytest.raises(CacheError, match=r"episode_000001\.npz has SHA-256"):
        CacheReader(swapped).features(torch.tensor([25]))
    build_cache(_config(), sim_root, swapped, repo_id=REPO_ID, variants=2, batch_size=4, progress=False)
    repaired, original = CacheReader(swapped), CacheReader(cache_dir)
    for index in (0, 25):
        assert torch.equal(
            repaired.features(torch.tensor([index]))[0][0], original.features(torch.tensor([index]))[0][0]
        )


def test_validate_reports_and_cleans_a_killed_builds_temporary_files(cache_dir, tmp_path):
    from lerobot_saivla.utils.locks import exclusive_writer

    cache = tmp_path / "cache"
    shutil.copytree(cache_dir, cache)
    leftover = cache / "episodes" / ".episode_000001.npz.abc123.tmp"
    leftover.write_bytes(b"half an episode")
    assert any("temporary file left by a killed build" in p and "--clean" in p for p in validate_cache(cache))
    with exclusive_writer(cache / "manifest.json", "saivla cache build"):  # a build running: nothing is touched
        assert validate_cache(cache, clean=True) == [validate_cache(cache)[0]]
        assert "a build is writing this cache now" in validate_cache(cache)[0] and leftover.exists()
    result = subprocess.run([SAIVLA, "cache", "validate", "--clean", str(cache)], capture_output=True, text=True,
                            env=ENV)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert not leftover.exists() and validate_cache(cache) == []
