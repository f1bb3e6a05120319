"""Stage-B training step time on the Stage-A feature cache vs with the live frozen Cerebrum, on the same batches
(paper §Feature Caching), for the embedded tiny Qwen3-VL and for a larger Qwen3-VL configuration with random
weights (timing only); plus Stage-A build time and cache size per episode.

The policy is the CPU preset (configs/policy/saivla_cpu.json) with the Cerebrum swapped in. A step is forward +
backward + AdamW update; the live step also runs the Cerebrum (under no_grad, as in training without a cache).

    python -m benchmarks.cache_speed --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from benchmarks.report import BENCHMARK_RESULTS, CPU_PRESET, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

REPO_ID = "local/cache_bench"
ROPE = {"rope_type": "default", "rope_theta": 5_000_000.0, "mrope_section": [24, 20, 20]}
# Random-weight Qwen3-VL configurations (timing only). They keep the tiny model's 1k-token tokenizer: the LM head
# is never run (logits_to_keep=1), so the vocabulary barely matters for the timing.
RANDOM_CEREBRUMS = {
    # Qwen3-VL-2B's shape at reduced depth and width.
    "mid Qwen3-VL (random weights)": (
        dict(hidden_size=1024, intermediate_size=3072, num_hidden_layers=8, num_attention_heads=8,
             num_key_value_heads=4, head_dim=128, max_position_embeddings=4096, rope_parameters=ROPE),
        dict(depth=8, hidden_size=512, intermediate_size=2048, num_heads=8, patch_size=16, spatial_merge_size=2,
             temporal_patch_size=2, out_hidden_size=1024, num_position_embeddings=2304,
             deepstack_visual_indexes=[1, 3, 5]),
    ),
    # Qwen3-VL-2B-Instruct's own text and vision sizes (the paper's smallest Cerebrum class).
    "Qwen3-VL-2B-shaped (random weights)": (
        dict(hidden_size=2048, intermediate_size=6144, num_hidden_layers=28, num_attention_heads=16,
             num_key_value_heads=8, head_dim=128, max_position_embeddings=4096, rope_parameters=ROPE),
        dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, patch_size=16, spatial_merge_size=2,
             temporal_patch_size=2, out_hidden_size=2048, num_position_embeddings=2304,
             deepstack_visual_indexes=[5, 11, 17]),
    ),
}  # fmt: skip


def make_random_cerebrum(directory: Path, text: dict, vision: dict) -> tuple[Path, int]:
    """Save a randomly initialised Qwen3-VL with the embedded model's processor; returns (dir, params)."""
    from transformers import AutoProcessor, Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from lerobot_saivla.cerebrum.embedded import embedded_cerebrum_dir

    tiny = embedded_cerebrum_dir()
    processor = AutoProcessor.from_pretrained(tiny)
    tiny_config = json.loads((tiny / "config.json").read_text())
    tokens = ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id")
    config = Qwen3VLConfig(
        text_config=dict(text, vocab_size=tiny_config["text_config"]["vocab_size"],
                         pad_token_id=tiny_config["text_config"].get("pad_token_id")),
        vision_config=dict(vision),
        **{k: tiny_config[k] for k in tokens},
    )  # fmt: skip
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration(config).eval()
    model.save_pretrained(directory, safe_serialization=True)
    processor.save_pretrained(directory)
    params = sum(p.numel() for p in model.parameters())
    del model
    return directory, params


def policy_config(cerebrum_id: str, **overrides):
    from lerobot_saivla.configuration_saivla import SaiVLAConfig

    preset = json.loads(CPU_PRESET.read_text())["policy"]
    preset.pop("type")
    preset = {k: tuple(v) if isinstance(v, list) else v for k, v in preset.items()}
    return SaiVLAConfig(**{**preset, "cerebrum_model_id": cerebrum_id, **overrides})


def time_steps(policy, batches, repeats: int) -> list[float]:
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    policy.train()
    times = []
    for step in range(repeats + 1):  # the first step warms up (allocations, lazy builds)
        batch = batches[step % len(batches)]
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        if step:
            times.append(time.perf_counter() - start)
    return times


def bench_cerebrum(name: str, cerebrum_id: str, params: int, root: Path, work: Path, batch_size: int, repeats: int):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_saivla.cache.build import build_cache

    cache = work / f"cache_{name}"
    start = time.perf_counter()
    manifest = build_cache(policy_config(cerebrum_id), root, cache, repo_id=REPO_ID, variants=2, progress=False)
    build_s = time.perf_counter() - start
    sizes = [(cache / e["file"]).stat().st_size for e in manifest["episodes"].values()]
    lengths = [e["length"] for e in manifest["episodes"].values()]
    delta = {"action": [i / 20 for i in range(20)]}
    dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)
    results = {}
    for mode in ("live", "cache"):
        torch.manual_seed(0)
        overrides = {"cerebrum_cache": str(cache)} if mode == "cache" else {}
        policy = make_policy(policy_config(cerebrum_id, **overrides), ds_meta=dataset.meta)
        preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
        generator = torch.Generator().manual_seed(0)
        batches = []
        for _ in range(3):
            indices = torch.randint(len(dataset), (batch_size,), generator=generator).tolist()
            frames = [dataset[i] for i in indices]
            batch = {
                k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)
            }
            batch["task"] = [f["task"] for f in frames]
            batches.append(preprocessor(batch))
        results[mode] = time_steps(policy, batches, repeats)
    live, cached = statistics.median(results["live"]), statistics.median(results["cache"])
    return {
        "cerebrum": name,
        "cerebrum_params": params,
        "d": manifest["d"],
        "layers": manifest["layers"],
        "stage_a_build_s": build_s,
        "stage_a_frames": sum(lengths),
        "calls_per_episode": statistics.mean(len(e["call_frames"]) for e in manifest["episodes"].values()),
        "cache_mb_per_episode": statistics.mean(sizes) / 1e6,
        "step_s_live": live,
        "step_s_cache": cached,
        "speedup": live / cached,
        "steps_live": results["live"],
        "steps_cache": results["cache"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5, help="Timed steps per mode (after one warm-up step).")
    parser.add_argument(
        "--cerebrums", nargs="*", default=list(RANDOM_CEREBRUMS), help="Random-weight configurations to time."
    )
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(os.cpu_count() or 1)
    from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    work = Path(tempfile.mkdtemp(prefix="cache_bench_"))
    try:
        root = work / "dataset"
        generator = GeneratorConfig(
            root=root, repo_id=REPO_ID, tasks={"move_by_distance": [0]}, episodes_per_task=args.episodes,
            image_size=(128, 128), video=False,
        )  # fmt: skip
        generate_dataset(generator)
        from transformers import AutoModelForImageTextToText

        from lerobot_saivla.cerebrum.embedded import embedded_cerebrum_dir

        tiny_params = sum(
            p.numel() for p in AutoModelForImageTextToText.from_pretrained(embedded_cerebrum_dir()).parameters()
        )
        timing = dict(root=root, work=work, batch_size=args.batch_size, repeats=args.repeats)
        rows = [bench_cerebrum("embedded tiny Qwen3-VL", EMBEDDED_CEREBRUM_ID, tiny_params, **timing)]
        for index, (name, (text, vision)) in enumerate(RANDOM_CEREBRUMS.items()):
            if name not in args.cerebrums:
                continue
            directory, params = make_random_cerebrum(work / f"cerebrum_{index}", text, vision)
            rows.append(bench_cerebrum(name, str(directory), params, **timing))
            shutil.rmtree(directory)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report = {"command": command_line(), "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU",
              "batch_size": args.batch_size, "policy": "configs/policy/saivla_cpu.json (128² views)",
              "random_cerebrums": RANDOM_CEREBRUMS, "rows": rows}  # fmt: skip
    lines = [
        "# Stage-B training step: feature cache vs live frozen Cerebrum",
        "",
        f"Command: `{report['command']}`  ",
        f"{report['machine']}; policy {report['policy']}, batch {args.batch_size}, median of {args.repeats} steps "
        "(forward + backward + AdamW) on the same batches; Cerebrum input 128², JSON prompts, 2 prompt variants "
        "cached.",
        "",
        "| Cerebrum | params | d | step live s | step cached s | speed-up | Stage A s (frames) | cache MB / episode |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['cerebrum']} | {row['cerebrum_params'] / 1e6:.1f} M | {row['d']} | {row['step_s_live']:.3f} | "
            f"{row['step_s_cache']:.3f} | {row['speedup']:.1f}× | {row['stage_a_build_s']:.1f} "
            f"({row['stage_a_frames']}) | {row['cache_mb_per_episode']:.2f} |"
        )
    for name, (text, vision) in RANDOM_CEREBRUMS.items():
        lines.append(f"\n{name}: text {json.dumps(text)}; vision {json.dumps(vision)}")
    write_report(args.output_dir, "cache_speed", report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
