"""Cerebellum per-forward latency, FLOPs and parameters vs LeRobot ACT's chunk prediction (same run, same inputs).

Paper §Complexity and Latency / Appendix "Timing Protocol": one ParaCAT forward decodes all K×D ternary
decisions, so its cost per forward is what execute-and-reuse amortises over K control steps. We time
  - the Cerebellum forward (ViT over every view + encoder over [C; V; W; s; q] + ParaCAT head) — the per-chunk cost,
  - the Pons adapter (runs once per Cerebrum call, every N chunks),
  - LeRobot ACT's `predict_action_chunk` on the same image(s) and state (ResNet-18 + transformer, chunk 100),
for the CPU preset and the paper defaults. Latency is the median of repeated runs after warm-up (torch threads
fixed); FLOPs come from torch's FlopCounterMode on the math attention path (the fused CPU kernels count 0).

    python -m benchmarks.cerebellum_latency --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.report import BENCHMARK_RESULTS, command_line, write_report
from lerobot_saivla.cerebellum import Cerebellum
from lerobot_saivla.pons import PonsAdapter

TEXT_DIM = 384  # all-MiniLM-L6-v2, the default frozen text encoder (its tokens are memoised per instruction)
TEXT_TOKENS = 32
CEREBRUM_TOKENS = 128  # tokens of one Cerebrum call per layer (vision + prompt), 3 layers
CEREBRUM_DIM = {"cpu_preset": 64, "paper_defaults": 2048}  # embedded tiny Qwen3-VL / Qwen3-VL-2B hidden size

PRESETS = {
    # The CPU preset of configs/policy/saivla_cpu.json.
    "cpu_preset": dict(
        dim_model=256, n_heads=4, n_layers=4, dim_feedforward=1024, image_size=(128, 128), patch_size=16,
        vision_dim=192, vision_layers=4, vision_heads=3, num_views=1, chunk_size=20, nc=24,
    ),
    # Paper Table "Key hyperparameters": L=6, d=1024, 8 heads, ViT-S/16 on a 256² main view + two 256² ROIs.
    "paper_defaults": dict(
        dim_model=1024, n_heads=8, n_layers=6, dim_feedforward=4096, image_size=(256, 256), patch_size=16,
        vision_dim=384, vision_layers=12, vision_heads=6, num_views=3, chunk_size=20, nc=24,
    ),
}  # fmt: skip


def build_saivla(preset: dict, action_dim: int, state_dim: int, cerebrum_dim: int):
    cerebellum = Cerebellum(
        action_dim=action_dim,
        chunk_size=preset["chunk_size"],
        state_dim=state_dim,
        num_views=preset["num_views"],
        dim_model=preset["dim_model"],
        n_heads=preset["n_heads"],
        n_layers=preset["n_layers"],
        dim_feedforward=preset["dim_feedforward"],
        dropout=0.0,
        image_size=preset["image_size"],
        patch_size=preset["patch_size"],
        vision_dim=preset["vision_dim"],
        vision_layers=preset["vision_layers"],
        vision_heads=preset["vision_heads"],
        text_dim=TEXT_DIM,
    ).eval()
    pons = PonsAdapter([cerebrum_dim] * 3, preset["dim_model"], preset["nc"], preset["n_heads"]).eval()
    return cerebellum, pons


def build_act(image_size: tuple[int, int], action_dim: int, state_dim: int):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    config = ACTConfig(
        device="cpu",
        pretrained_backbone_weights=None,
        input_features={
            "observation.images.main": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_size)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    return ACTPolicy(config).eval(), config


def median_latency_ms(fn, warmup: int, repeats: int) -> float:
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def count_flops(fn) -> int:
    """FLOPs of one call on the math attention path with the MHA fast path off (both are invisible otherwise)."""
    fastpath = getattr(torch.backends.mha, "set_fastpath_enabled", None)
    previous = torch.backends.mha.get_fastpath_enabled() if fastpath else None
    if fastpath:
        fastpath(False)
    try:
        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), sdpa_kernel(SDPBackend.MATH), counter:
            fn()
        return int(counter.get_total_flops())
    finally:
        if fastpath:
            fastpath(previous)


def parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    for name, preset in PRESETS.items():
        if args.presets and name not in args.presets:
            continue
        repeats = args.repeats if name == "cpu_preset" else max(3, args.repeats // 3)
        batch = args.batch_size
        cerebellum, pons = build_saivla(preset, args.action_dim, args.state_dim, CEREBRUM_DIM[name])
        views = torch.rand(batch, preset["num_views"], 3, *preset["image_size"])
        context = torch.randn(batch, preset["nc"], preset["dim_model"])
        text = (torch.randn(batch, TEXT_TOKENS, TEXT_DIM), torch.ones(batch, TEXT_TOKENS, dtype=torch.bool))
        state = torch.randn(batch, args.state_dim)
        cerebrum_states = [torch.randn(batch, CEREBRUM_TOKENS, CEREBRUM_DIM[name]).half() for _ in range(3)]
        cerebrum_mask = torch.ones(batch, CEREBRUM_TOKENS, dtype=torch.bool)

        def cerebellum_forward(cerebellum=cerebellum, context=context, views=views, text=text, state=state):
            return cerebellum(context, views, text, state)

        def pons_forward(pons=pons, states=cerebrum_states, mask=cerebrum_mask):
            return pons(states, mask)

        act, act_config = build_act(preset["image_size"], args.action_dim, args.state_dim)
        act_batch = {"observation.images.main": views[:, 0], "observation.state": state}

        def act_forward(act=act, act_batch=act_batch):
            return act.predict_action_chunk(act_batch)

        saivla_ms = median_latency_ms(cerebellum_forward, args.warmup, repeats)
        act_ms = median_latency_ms(act_forward, args.warmup, repeats)
        pons_ms = median_latency_ms(pons_forward, args.warmup, repeats)
        k = preset["chunk_size"]
        row = {
            "preset": name,
            "views": preset["num_views"],
            "image_size": list(preset["image_size"]),
            "K": k,
            "D": args.action_dim,
            "cerebellum_params": parameters(cerebellum),
            "pons_params": parameters(pons),
            "cerebellum_forward_ms": saivla_ms,
            "cerebellum_gflops": count_flops(cerebellum_forward) / 1e9,
            "pons_forward_ms": pons_ms,
            "pons_gflops": count_flops(pons_forward) / 1e9,
            "act_params": parameters(act),
            "act_chunk_size": act_config.chunk_size,
            "act_chunk_ms": act_ms,
            "act_gflops": count_flops(act_forward) / 1e9,
            "latency_ratio_saivla_over_act": saivla_ms / act_ms,
            "per_action_step_ms_saivla": saivla_ms / k,
            "per_action_step_ms_act": act_ms / act_config.chunk_size,
        }
        rows.append(row)
        print(json.dumps(row, indent=2))
    return {
        "command": command_line(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "threads": args.threads,
        },
        "batch_size": args.batch_size,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "rows": rows,
    }


def to_markdown(report: dict) -> str:
    lines = [
        "# Cerebellum forward vs LeRobot ACT chunk prediction",
        "",
        f"Command: `{report['command']}`  ",
        f"Machine: {report['machine']['platform']}, {report['machine']['cpu_count']} CPUs, torch "
        f"{report['machine']['torch']}, {report['machine']['threads']} threads; batch {report['batch_size']}; "
        f"median of {report['repeats']} runs (paper defaults: a third of that, at least 3).",
        "",
        "| preset | views | K×D | Cerebellum params | fwd ms | GFLOPs | Pons ms (every N chunks) | "
        "ACT params | ACT chunk ms | ACT GFLOPs | latency ratio SaiVLA/ACT | ms per action step SaiVLA / ACT |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:
        lines.append(
            f"| {row['preset']} | {row['views']}×{row['image_size'][0]}² | {row['K']}×{row['D']} | "
            f"{row['cerebellum_params'] / 1e6:.2f} M | {row['cerebellum_forward_ms']:.1f} | "
            f"{row['cerebellum_gflops']:.2f} | {row['pons_forward_ms']:.1f} | {row['act_params'] / 1e6:.1f} M | "
            f"{row['act_chunk_ms']:.1f} | {row['act_gflops']:.2f} | {row['latency_ratio_saivla_over_act']:.2f} | "
            f"{row['per_action_step_ms_saivla']:.2f} / {row['per_action_step_ms_act']:.2f} |"
        )
    lines += [
        "",
        "ACT runs with its LeRobot defaults (ResNet-18 backbone without pretrained weights, chunk 100, one camera:",
        "ACT sees the main view only) on the same image and state tensors. The Cerebellum time excludes the frozen",
        "text encoder (its tokens are memoised per instruction) and the Cerebrum (once every N chunks, timed in the",
        "compute-aware evaluation).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument("--presets", nargs="*", choices=list(PRESETS), default=None)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--action-dim", type=int, default=16)
    parser.add_argument("--state-dim", type=int, default=16)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    report = run(args)
    write_report(args.output_dir, "cerebellum_latency", report, to_markdown(report))


if __name__ == "__main__":
    main()
