"""Timing protocol (paper §Complexity and Latency, Appendix "Timing Protocol"): ParaCAT's single forward vs a
flow-matching head (10 Euler steps) and a diffusion head (DDIM, 10 steps) on the same Cerebellum trunk, each both
naive (the whole trunk per step) and prefix-cached (observation prefix encoded once, only the action tokens re-run
per step, as pi0 does); ParaCAT with one query per step (K tokens instead of K·D); LeRobot's ACT and diffusion
policy (the optional `bench` extra) as external references. Matched conditions: same CPU threads, 128² main view,
batch, trunk depth / width and observation tokens. Median of repeated runs; FLOPs (torch's flop counter, math
attention) and token counts beside each latency; training steps/s at a matched batch.

    python -m benchmarks.head_timing --output-dir benchmarks/results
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
import torch.nn.functional as F

from benchmarks.report import BENCHMARK_RESULTS, CPU_PRESET, command_line, write_report
from lerobot_saivla.cerebellum import Cerebellum
from lerobot_saivla.eval.flops import count_flops
from lerobot_saivla.eval.heads import IterativeActionHead

ACTION_DIM, TEXT_TOKENS, TEXT_DIM = 16, 32, 384  # sim D; MiniLM tokens (encoded once per task, outside the head)


def make_trunk(policy: dict, query_layout: str = "per_dimension") -> Cerebellum:
    """The CPU preset's Cerebellum (untrained, seeded), with the paper's K·D queries or the per-step layout."""
    torch.manual_seed(0)
    return Cerebellum(
        action_dim=ACTION_DIM, chunk_size=policy["chunk_size"], state_dim=ACTION_DIM, num_views=1,
        dim_model=policy["dim_model"], n_heads=policy["n_heads"], n_layers=policy["n_layers"],
        dim_feedforward=policy["dim_feedforward"], dropout=0.0, image_size=tuple(policy["image_size"]),
        patch_size=policy["patch_size"], vision_dim=policy["vision_dim"], vision_layers=policy["vision_layers"],
        vision_heads=policy["vision_heads"], text_dim=TEXT_DIM, query_layout=query_layout,
    ).eval()  # fmt: skip


def inputs(policy: dict, batch: int):
    generator = torch.Generator().manual_seed(0)
    size = tuple(policy["image_size"])
    context = torch.randn(batch, policy["pons_num_context_tokens"], policy["dim_model"], generator=generator)
    views = torch.rand(batch, 1, 3, *size, generator=generator)
    text = (torch.randn(batch, TEXT_TOKENS, TEXT_DIM, generator=generator), torch.ones(batch, TEXT_TOKENS, dtype=bool))
    state = torch.randn(batch, ACTION_DIM, generator=generator)
    return context, views, text, state


def median_ms(function, repeats: int) -> float:
    with torch.inference_mode():
        function()  # warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            function()
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def train_steps_per_s(parameters, loss_fn, repeats: int) -> float:
    optimizer = torch.optim.AdamW(parameters, lr=1e-4)
    times = []
    for step in range(repeats + 1):
        start = time.perf_counter()
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        if step:
            times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times)


def lerobot_reference(kind: str, policy: dict, batch: int, repeats: int) -> dict | None:
    """ACT / diffusion predicting one chunk from the same 128² view and 16-D state (their own default trunks)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    features = {
        "observation.images.main": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *policy["image_size"])),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(ACTION_DIM,)),
    }
    output = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        config = ACTConfig(
            device="cpu", pretrained_backbone_weights=None, chunk_size=policy["chunk_size"],
            n_action_steps=policy["chunk_size"], input_features=features, output_features=output,
        )  # fmt: skip
        model = ACTPolicy(config).eval()
        name, steps = "LeRobot ACT (default trunk, ResNet-18)", 1
    else:
        try:
            from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
            from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        except ImportError:
            return None
        config = DiffusionConfig(
            device="cpu", pretrained_backbone_weights=None, noise_scheduler_type="DDIM", num_inference_steps=10,
            horizon=24, n_action_steps=policy["chunk_size"], n_obs_steps=2, crop_shape=None,
            input_features=features, output_features=output,
        )  # fmt: skip
        model = DiffusionPolicy(config).eval()
        name, steps = "LeRobot diffusion policy (UNet, DDIM 10 steps)", 10
    generator = torch.Generator().manual_seed(0)
    n_obs = getattr(config, "n_obs_steps", 1)
    shape = (batch, n_obs) if kind == "diffusion" else (batch,)
    batch_input = {
        "observation.images.main": torch.rand(*shape, 3, *policy["image_size"], generator=generator),
        "observation.state": torch.randn(*shape, ACTION_DIM, generator=generator),
    }
    if kind == "diffusion":  # the policy stacks its observation queue itself in select_action; time the sampler
        run = lambda: model.diffusion.generate_actions(  # noqa: E731
            {**batch_input, "observation.images": batch_input["observation.images.main"][:, :, None]}
        )
    else:
        run = lambda: model.predict_action_chunk(batch_input)  # noqa: E731
    flops, _ = count_flops(run)
    return {"head": name, "steps": steps, "ms": median_ms(run, repeats), "flops": flops,
            "params": sum(p.numel() for p in model.parameters())}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=1, help="Inference batch.")
    parser.add_argument("--train-batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--steps", type=int, default=10, help="Integration / denoising steps of the iterative heads.")
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(os.cpu_count() or 1)
    policy = json.loads(CPU_PRESET.read_text())["policy"]
    trunk = make_trunk(policy)
    context, views, text, state = inputs(policy, args.batch)
    prefix_tokens = trunk.observation_prefix(context, views, text, state)[0].shape[1]
    chunk = policy["chunk_size"]
    flow = IterativeActionHead(trunk, "flow", args.steps).eval()
    ddim = IterativeActionHead(trunk, "ddim", args.steps).eval()
    per_step = make_trunk(policy, "per_step")  # `--policy.action_query_layout=per_step`
    variants = [
        ("ParaCAT (ours): K·D queries, one forward", 1, chunk * ACTION_DIM, lambda: trunk(context, views, text, state)),
        ("ParaCAT per-step queries (K tokens, D×3 logits each)", 1, chunk,
         lambda: per_step(context, views, text, state)),
        (f"flow matching, {args.steps} steps, prefix cached", args.steps, chunk,
         lambda: flow.sample(context, views, text, state, cached=True)),
        (f"flow matching, {args.steps} steps, naive (whole trunk per step)", args.steps, chunk,
         lambda: flow.sample(context, views, text, state, cached=False)),
        (f"diffusion DDIM, {args.steps} steps, prefix cached", args.steps, chunk,
         lambda: ddim.sample(context, views, text, state, cached=True)),
        (f"diffusion DDIM, {args.steps} steps, naive (whole trunk per step)", args.steps, chunk,
         lambda: ddim.sample(context, views, text, state, cached=False)),
    ]  # fmt: skip
    rows = []
    for name, steps, action_tokens, run in variants:
        flops, _ = count_flops(run)
        rows.append({"head": name, "steps": steps, "prefix_tokens": prefix_tokens, "action_tokens": action_tokens,
                     "ms": median_ms(run, args.repeats), "flops": flops})  # fmt: skip
    for kind in ("act", "diffusion"):
        reference = lerobot_reference(kind, policy, args.batch, max(3, args.repeats // 4))
        if reference is None:
            rows.append({"head": "LeRobot diffusion policy", "missing": "pip install -e '.[bench]' (diffusers)"})
        else:
            rows.append({**reference, "prefix_tokens": None, "action_tokens": None})
    paracat = rows[0]["ms"]
    for row in rows:
        if "ms" in row:
            row["ratio_vs_paracat"] = row["ms"] / paracat

    # Training steps/s at a matched batch (forward + backward + AdamW on trunk + head).
    tc, tv, tt, ts = inputs(policy, args.train_batch)
    labels = torch.randint(0, 3, (args.train_batch, chunk, ACTION_DIM))
    actions = torch.randn(args.train_batch, chunk, ACTION_DIM)
    trunk.train()
    train = {
        "ParaCAT (ours)": train_steps_per_s(
            list(trunk.parameters()), lambda: F.cross_entropy(trunk(tc, tv, tt, ts).flatten(0, 2), labels.flatten()), 5
        ),
        "ParaCAT per-step queries": train_steps_per_s(
            list(per_step.parameters()),
            lambda: F.cross_entropy(per_step(tc, tv, tt, ts).flatten(0, 2), labels.flatten()), 5,
        ),
        "flow matching": train_steps_per_s(
            list(flow.parameters()), lambda: flow.training_loss(tc, tv, actions, tt, ts), 5
        ),
        "diffusion DDIM": train_steps_per_s(
            list(ddim.parameters()), lambda: ddim.training_loss(tc, tv, actions, tt, ts), 5
        ),
    }  # fmt: skip
    report = {"command": command_line(), "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU, torch "
              f"{torch.__version__}", "batch": args.batch, "train_batch": args.train_batch, "trunk": policy,
              "rows": rows, "train_steps_per_s": train}  # fmt: skip
    lines = [
        "# Timing protocol: ParaCAT vs iterative heads on the same Cerebellum trunk",
        "",
        f"Command: `{report['command']}`  ",
        f"{report['machine']}; batch {args.batch}; trunk = CPU preset (d {policy['dim_model']}, {policy['n_layers']} "
        f"layers, ViT {policy['vision_dim']}×{policy['vision_layers']}, 128² view); {prefix_tokens} observation "
        f"tokens (Nc {policy['pons_num_context_tokens']} + 64 patches + {TEXT_TOKENS} text + 1 state); K = {chunk}, "
        f"D = {ACTION_DIM}; median of {args.repeats} runs. Text tokens are encoded once per task outside the head.",
        "",
        "| head | steps | action tokens | latency ms | × ParaCAT | GFLOP |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        if "missing" in row:
            lines.append(f"| {row['head']} | – | – | not run: {row['missing']} | – | – |")
            continue
        tokens = row["action_tokens"] if row["action_tokens"] is not None else "–"
        lines.append(f"| {row['head']} | {row['steps']} | {tokens} | {row['ms']:.1f} | {row['ratio_vs_paracat']:.2f} | "
                     f"{row['flops'] / 1e9:.2f} |")  # fmt: skip
    lines += ["", f"Training steps/s at batch {args.train_batch} (forward + backward + AdamW):", "",
              "| head | steps/s |", "| --- | --- |"]  # fmt: skip
    lines += [f"| {name} | {value:.2f} |" for name, value in train.items()]
    write_report(args.output_dir, "head_timing", report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
