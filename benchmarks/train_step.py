"""CPU cost of one Stage-B training step (forward + backward + AdamW) of the training variants (`VARIANTS`: the
`lerobot-train` flags of each policy, which `experiments/train_budget.py` trains under one CPU budget), through the
real LeRobot path: `make_dataset` → `make_policy` → the policy's preprocessor → `policy.forward`, on the
same batches, one thread. This is what sets how many steps a CPU budget buys.

Variants: ``saivla`` (the CPU preset as shipped), ``saivla_attention_dropout`` (the same with
``--policy.attention_dropout=0.1``: attention dropout forces PyTorch's math attention path on CPU; it was the
default before the fused-kernel change), ``saivla_roi_off``, ``saivla_bf16`` / ``act_bf16`` (``--policy.use_amp=true``:
the forward under bf16 autocast, as `lerobot-train` runs it through Accelerate), ``saivla_small`` (the preset at half
width and depth: d 128, 2 + 2 layers, no dropout), ``saivla_per_step`` / ``saivla_per_step_bf16`` (K per-step action
queries instead of K·D, ``--policy.action_query_layout=per_step``) and ``act`` (LeRobot ACT as
`experiments/train_budget.py` trains it).
Reported: CPU seconds per step of this process (`time.process_time`, so other jobs on the machine do not inflate it),
wall seconds, and each variant's ratio to ACT.

Without ``--dataset-root`` a small 256² dataset (2 episodes of move_by_distance/0) is generated with `saivla generate`
and its Stage-A cache built in ``--work-dir``.

    python -m benchmarks.train_step --output-dir benchmarks/results
    python -m benchmarks.train_step --dataset-root $RUNS/standard_256 --repo-id local/saivla_standard \
        --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.report import BENCHMARK_RESULTS, BIN, CPU_PRESET, FAST_CPU_PRESET, command_line, write_report


def _saivla(args, extra=(), preset=CPU_PRESET) -> list[str]:
    return [f"--config_path={preset}", f"--policy.cerebrum_cache={args.work_dir / 'cache'}", *extra]


VARIANTS = {
    "saivla": lambda args: _saivla(args),
    "saivla_roi_off": lambda args: _saivla(args, ["--policy.use_roi=false"]),
    "saivla_soft_labels": lambda args: _saivla(args, ["--policy.label_window=5"]),
    "saivla_fast": lambda args: _saivla(args, preset=FAST_CPU_PRESET),
    "saivla_fast_pixels": lambda args: _saivla(args, ["--policy.use_environment_state=false"], preset=FAST_CPU_PRESET),
    "act": lambda args: [
        "--policy.type=act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
    ],
}
"""Training variant → its policy flags of `lerobot-train` (``args.work_dir``: where the Stage-A cache is)."""
NEEDS_CACHE = {"saivla", "saivla_roi_off", "saivla_soft_labels", "saivla_fast", "saivla_fast_pixels"}
"""The variants that train on a Stage-A cache (``<work-dir>/cache``)."""
SMALL = [
    "--policy.dim_model=128",
    "--policy.dim_feedforward=512",
    "--policy.n_layers=2",
    "--policy.dropout=0",
    "--policy.vision_dim=128",
    "--policy.vision_layers=2",
    "--policy.vision_heads=2",
]
PER_STEP = ["--policy.action_query_layout=per_step"]
LOW_RES = ["--policy.image_size=[64,64]", "--policy.roi_size=[32,32]"]
EXTRA = {
    "saivla_attention_dropout": ("saivla", ["--policy.attention_dropout=0.1"]),
    "saivla_bf16": ("saivla", ["--policy.use_amp=true"]),
    "saivla_small": ("saivla", SMALL),
    "saivla_per_step": ("saivla", ["--policy.action_query_layout=per_step"]),
    "saivla_per_step_bf16": ("saivla", ["--policy.action_query_layout=per_step", "--policy.use_amp=true"]),
    "act_bf16": ("act", ["--policy.use_amp=true"]),
    "saivla_per_step_small": ("saivla", [*PER_STEP, *SMALL]),
    "saivla_per_step_small_64": ("saivla", [*PER_STEP, *SMALL, *LOW_RES]),
    "saivla_per_step_small_64_d96": (
        "saivla",
        [*PER_STEP, *SMALL, *LOW_RES, "--policy.dim_model=96", "--policy.dim_feedforward=384"],
    ),
    # The fast preset's vision levers, pixels only (their cost; the patch lever's progress: docs/experiments.md).
    "saivla_fast_pixels_patch8": ("saivla_fast_pixels", ["--policy.patch_size=8"]),
    "saivla_fast_pixels_vit256": ("saivla_fast_pixels", ["--policy.vision_dim=256", "--policy.vision_heads=4"]),
    "saivla_fast_pixels_view96": ("saivla_fast_pixels", ["--policy.image_size=[96,96]"]),
    # The auxiliary object-position probe (needs a dataset recorded with --environment-state, e.g. data/ee_64v).
    "saivla_fast_pixels_aux": ("saivla_fast_pixels", ["--policy.aux_object_position_weight=1.0"]),
}


DESCRIPTIONS = {
    "saivla": "the CPU preset (`configs/policy/saivla_cpu.json`)",
    "saivla_fast": "the fast CPU preset (`configs/policy/saivla_cpu_fast.json`): per-step queries, d 96, 2 + 2 "
    "layers, 64² main view, 32² ROIs, no dropout",
    "saivla_fast_pixels": "the fast CPU preset without the privileged object pose (`--policy.use_environment_state="
    "false`): pixels, state and instruction only",
    "saivla_attention_dropout": "attention dropout 0.1 (Cerebellum, its ViT, ROI fusion, Pons): CPU math attention",
    "saivla_roi_off": "without the wrist ROIs",
    "saivla_soft_labels": "labels smoothed over 5 steps (`--policy.label_window=5`)",
    "saivla_bf16": "bf16 autocast (`--policy.use_amp=true`)",
    "saivla_small": "d 128, 2 Cerebellum + 2 ViT layers, ViT width 128, no dropout",
    "saivla_per_step": "K per-step action queries with a D×3 head (`--policy.action_query_layout=per_step`)",
    "saivla_per_step_bf16": "per-step queries under bf16 autocast",
    "act": "LeRobot ACT (no pretrained backbone)",
    "act_bf16": "ACT under bf16 autocast",
    "saivla_per_step_small": "per-step queries, d 128, 2 Cerebellum + 2 ViT layers, ViT width 128, no dropout",
    "saivla_per_step_small_64": "as saivla_per_step_small with a 64² main view and 32² wrist ROIs",
    "saivla_per_step_small_64_d96": "as saivla_per_step_small_64 at width d 96 (feed-forward 384)",
    "saivla_fast_pixels_patch8": "saivla_fast_pixels with 8-pixel ViT patches: 64 main-view tokens (was 16), 16 per "
    "wrist ROI (was 4)",
    "saivla_fast_pixels_vit256": "saivla_fast_pixels with ViT width 256 (was 128), 4 heads",
    "saivla_fast_pixels_view96": "saivla_fast_pixels with a 96² main view (36 main-view tokens, was 16)",
    "saivla_fast_pixels_aux": "saivla_fast_pixels with the auxiliary object-position probe of its visual tokens "
    "(`--policy.aux_object_position_weight=1`; training only)",
}


def prepare_dataset(args) -> None:
    if args.dataset_root is None:
        args.dataset_root = args.work_dir / "dataset"
        if not (args.dataset_root / "meta" / "info.json").is_file():
            subprocess.run(
                [str(BIN / "saivla"), "generate", "--root", str(args.dataset_root), "--repo-id", args.repo_id,
                 "--tasks", "move_by_distance:0@2", "--image-size", "256", "256", "--workers", "1"],
                check=True,
            )  # fmt: skip
    cache = args.work_dir / "cache"
    if not (cache / "manifest.json").is_file():
        subprocess.run(
            [str(BIN / "saivla"), "cache", "build", "--dataset-root", str(args.dataset_root), "--repo-id",
             args.repo_id, "--output", str(cache), "--config", str(CPU_PRESET)],
            check=True,
        )  # fmt: skip


def measure(args, variant: str) -> dict:
    import draccus
    import torch
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_saivla  # noqa: F401  (registers the policy)

    base, extra = EXTRA.get(variant, (variant, []))
    cli = [*VARIANTS[base](args), *extra, f"--dataset.repo_id={args.repo_id}", f"--dataset.root={args.dataset_root}",
           f"--batch_size={args.batch_size}", f"--output_dir={args.work_dir / 'out' / variant}",
           "--seed=1000"]  # fmt: skip
    cfg = draccus.parse(TrainPipelineConfig, args=cli)
    cfg.validate()
    torch.manual_seed(1000)
    dataset = make_dataset(cfg)
    policy = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, generator=generator)
    batches, data_cpu = [], []
    iterator, data_start = iter(loader), time.process_time()
    for raw in iterator:  # the same batches for every variant, prepared outside the timed steps
        for key in dataset.meta.camera_keys:
            if key in raw and raw[key].dtype == torch.uint8:  # as lerobot-train does before the preprocessor
                raw[key] = raw[key].float() / 255.0
        batches.append(preprocessor(raw))
        data_cpu.append(time.process_time() - data_start)  # loading (no workers, as train_budget) + preprocessing
        if len(batches) == args.warmup + args.steps:
            break
        data_start = time.process_time()
    modules = forward_timers(policy)
    cpu, wall, phases = [], [], {"forward": [], "backward": [], "optimizer": []}
    for index, batch in enumerate(batches):
        for timer in modules.values():
            timer["step"] = 0.0
        cpu_start, wall_start = time.process_time(), time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.policy.use_amp):  # as Accelerate's bf16 mode
            loss, _ = policy.forward(batch)
        forward_end = time.process_time()
        loss.backward()
        backward_end = time.process_time()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if index >= args.warmup:
            cpu.append(time.process_time() - cpu_start)
            wall.append(time.perf_counter() - wall_start)
            for phase, seconds in zip(phases, (forward_end - cpu_start, backward_end - forward_end,
                                               time.process_time() - backward_end), strict=True):  # fmt: skip
                phases[phase].append(seconds)
            for timer in modules.values():
                timer["steps"].append(timer["step"])
    parameters = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    return {"cpu_s_per_step": statistics.median(cpu), "wall_s_per_step": statistics.median(wall),
            "data_cpu_s_per_step": statistics.median(data_cpu[args.warmup :] or data_cpu),
            "steps": len(cpu), "trainable_parameters": parameters,
            "phase_cpu_s": {phase: statistics.median(values) for phase, values in phases.items()},
            "forward_cpu_s_by_module": {name: statistics.median(t["steps"]) for name, t in modules.items()},
            }  # fmt: skip


def _data_ms(row: dict, batch_size: int) -> str:
    seconds = row.get("data_cpu_s_per_step")  # absent in reports written before it was measured
    return "–" if seconds is None else f"{1000 * seconds / batch_size:.0f}"


def forward_timers(policy) -> dict[str, dict]:
    """CPU time of each saivla part's forward per step (Pons, Cerebellum ViT on the main view and the ROIs, ROI
    fusion, Cerebellum blocks), through forward hooks; {} for other policies."""
    from torch.nn import ModuleList

    parts = {"pons": getattr(policy, "pons", None)}
    cerebellum = getattr(policy, "cerebellum", None)
    if cerebellum is not None:
        parts |= {"vit": cerebellum.vit, "roi_fusion": cerebellum.roi_fusion, "cerebellum_blocks": cerebellum.blocks}
    timers = {}
    for name, module in parts.items():
        if module is None:
            continue
        timer = timers[name] = {"step": 0.0, "steps": [], "start": []}
        blocks = list(module) if isinstance(module, ModuleList) else [module]
        for block in blocks:
            block.register_forward_pre_hook(lambda *_, t=timer: t["start"].append(time.process_time()))
            block.register_forward_hook(lambda *_, t=timer: t.__setitem__("step", t["step"] + time.process_time()
                                                                          - t["start"].pop()))  # fmt: skip
    return timers


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("SVT_LOG", "1")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, default=None)
    parser.add_argument("--repo-id", default="local/saivla_train_step")
    parser.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "saivla_train_step")
    parser.add_argument("--variants", nargs="+", choices=sorted({*VARIANTS, *EXTRA}),
                        default=["saivla", "saivla_attention_dropout", "saivla_roi_off", "saivla_bf16", "saivla_small",
                                 "act", "act_bf16"])  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument("--name", default="train_step", help="Report file stem in --output-dir.")
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    prepare_dataset(args)

    import torch

    torch.set_num_threads(1)
    results = {}
    for variant in args.variants:
        results[variant] = measure(args, variant)
        print(variant, results[variant], flush=True)
    reference = results.get("act")
    lines = [
        "# One training step on CPU (forward + backward + AdamW), one thread",
        "",
        f"Command: `{command_line()}`  ",
        f"Batch {args.batch_size}, 256² frames (each variant resizes them to its own view), dataset "
        f"`{args.dataset_root}`; median over {args.steps} steps "
        f"after {args.warmup} warm-up steps, same batches for every variant. torch {torch.__version__}, "
        f"{os.cpu_count()} CPUs on the machine. CPU s = this process's CPU time (robust to other jobs). Data ms / "
        "sample: loading a batch through LeRobot's dataset (no workers, as `experiments/train_budget.py` trains) and "
        "the preprocessor, per sample, on top of the step (it depends on the dataset's storage: video or images).",
        "",
        "| variant | what | trainable params | CPU s / step | ms / sample | wall s / step | CPU time vs ACT (fp32) "
        "| data ms / sample |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for variant, row in results.items():
        ratio = f"{row['cpu_s_per_step'] / reference['cpu_s_per_step']:.2f}×" if reference else "–"
        lines.append(f"| {variant} | {DESCRIPTIONS[variant]} | {row['trainable_parameters'] / 1e6:.1f} M | "
                     f"{row['cpu_s_per_step']:.2f} | "
                     f"{1000 * row['cpu_s_per_step'] / args.batch_size:.0f} | {row['wall_s_per_step']:.2f} | "
                     f"{ratio} | {_data_ms(row, args.batch_size)} |")  # fmt: skip
    lines += ["", "Where the CPU time of a step goes (medians; forward parts measured with forward hooks):", "",
              "| variant | forward s | backward s | optimizer s | forward: Pons | ViT | ROI fusion | Cerebellum "
              "blocks |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for variant, row in results.items():
        parts = row["forward_cpu_s_by_module"]
        lines.append(f"| {variant} | " + " | ".join(f"{row['phase_cpu_s'][p]:.2f}" for p in ("forward", "backward",
                     "optimizer")) + " | " + " | ".join(f"{parts[p]:.3f}" if p in parts else "–" for p in
                     ("pons", "vit", "roi_fusion", "cerebellum_blocks")) + " |")  # fmt: skip
    payload = {"command": command_line(), "torch": torch.__version__, "batch_size": args.batch_size,
               "results": results}  # fmt: skip
    write_report(args.output_dir, args.name, payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
