"""The ``saivla`` command: the package's own tools for what LeRobot has no command for.

Subcommands:
    cerebrum   run the frozen Cerebrum once on an image and an instruction and print per-layer feature shapes.
    generate   write expert demonstrations of the bimanual sim as a LeRobotDataset v3 (fast, no real-time pacing).
    cache      Stage-A Cerebrum feature cache: build, merge (shards), validate, view.
    eval       compute-aware evaluation of a checkpoint (any LeRobot policy) on the sim suites, resumable.
    ablate     one-factor-at-a-time ablation (N, stability, K, Nc, layers, roi) through the same evaluation.
    demo       the whole system end to end: sim data → Stage-A cache → lerobot-train → evaluation → report.
    rl         Cerebellum-only reinforcement learning in the sim from a behaviour-cloned checkpoint.
    publish    push a checkpoint folder (weights, config, processors, our model card, an evaluation) to the Hub.
    meta       rebuild a sim dataset's meta/saivla.json after LeRobot's edit tools dropped it.
    resume-train  print the lerobot-train command that resumes a killed run from its last complete checkpoint.
    serve      LeRobot's async policy server with saivla admitted (clients: lerobot.async_inference.robot_client).

Each subcommand imports its module when it runs (the only function-level imports of the package's own modules),
so ``saivla --help`` and LeRobot's plugin discovery never load the sim, the VLM or the training stack.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID
from lerobot_saivla.cerebrum.prompts import PROMPT_TEMPLATES
from lerobot_saivla.executor import DECODINGS


def _add_cerebrum_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "cerebrum",
        help="Run the frozen Cerebrum on one image + instruction and print its per-layer feature shapes.",
        description=(
            "Run the frozen Cerebrum (paper §Method) once and print the hidden states it exposes. By default it "
            f"uses the embedded offline model {EMBEDDED_CEREBRUM_ID!r} (random weights, no pretrained "
            "semantics) on a synthetic tabletop image."
        ),
    )
    parser.add_argument("--instruction", default="put the red cube into the pot", help="Task instruction.")
    parser.add_argument("--model", default=EMBEDDED_CEREBRUM_ID, help="Hub id, local directory or the embedded id.")
    parser.add_argument("--revision", default=None, help="Hub revision of --model.")
    parser.add_argument("--image", default=None, help="RGB image file; omitted: a synthetic tabletop image.")
    parser.add_argument("--template", default="json", choices=PROMPT_TEMPLATES, help="Prompt template.")
    parser.add_argument(
        "--layers",
        type=int,
        nargs="+",
        default=None,
        help="Explicit hidden-state indices (0 = embeddings, -1 = last); default early / mid / late.",
    )
    parser.add_argument("--image-size", type=int, nargs=2, default=(256, 256), metavar=("H", "W"))
    parser.add_argument("--device", default="cpu")
    parser.set_defaults(handler=_run_cerebrum)


def _run_cerebrum(args: argparse.Namespace) -> int:
    from lerobot_saivla.cerebrum.model import FrozenCerebrum
    from lerobot_saivla.cerebrum.probe import describe_features, load_image, synthetic_tabletop_image

    image = load_image(args.image) if args.image else synthetic_tabletop_image(*args.image_size)
    cerebrum = FrozenCerebrum(
        args.model,
        revision=args.revision,
        layer_indices=args.layers,
        image_size=tuple(args.image_size),
        prompt_template=args.template,
    ).to(args.device)
    features = cerebrum(image[None], [args.instruction])
    print(f"Cerebrum: {args.model} ({cerebrum.num_layers} decoder layers, hidden size {cerebrum.hidden_size})")
    print(f"Image: {args.image or 'synthetic tabletop'} {tuple(image.shape)} -> resized to {cerebrum.image_size}")
    print(
        f"Prompt ({cerebrum.prompt_builder.prompt_id}, hash {cerebrum.prompt_builder.prompt_hash[:12]}): "
        f"{features.prompts[0]}"
    )
    print(f"Tokens: {int(features.attention_mask.sum())} (attention mask {tuple(features.attention_mask.shape)})")
    for row in describe_features(cerebrum, features):
        print(
            f"  {row['role']:>6}  layer {row['layer']:>2}/{row['of_layers']}  shape {row['shape']}  "
            f"{row['dtype']}  mean token norm {row['mean_token_norm']:.3f}"
        )
    return 0


def _add_generate_parser(subparsers: argparse._SubParsersAction) -> None:
    from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT

    parser = subparsers.add_parser(
        "generate",
        help="Write scripted-expert demonstrations of the bimanual sim as a LeRobotDataset v3.",
        description=(
            "Fast generator: the sim's scripted experts, one demonstration per episode, in the format "
            "lerobot-record --robot.type=saivla_sim writes (plus seeds and stratified splits in meta/saivla.json)."
        ),
    )
    parser.add_argument("--root", required=True, type=Path, help="Dataset folder to create (or continue: --resume).")
    parser.add_argument("--repo-id", default="local/saivla_bimanual", help="Dataset repo id (name in LeRobot).")
    from lerobot_saivla.recording.generate import STANDARD_SETS

    what = parser.add_mutually_exclusive_group()
    what.add_argument(
        "--tasks",
        nargs="+",
        default=["put_in_pot:0"],
        help="Suites and task ids, e.g. put_in_pot:0,1,2@50 move_by_distance (a bare suite: all its tasks; @N: "
        "episodes per task for that suite).",
    )
    what.add_argument(
        "--set",
        choices=sorted(STANDARD_SETS),
        help="A named standard training set: " + "; ".join(f"{k} = {' '.join(v)}" for k, v in STANDARD_SETS.items()),
    )
    parser.add_argument("--episodes-per-task", type=int, default=50, help="Default episodes per task.")
    parser.add_argument("--image-size", type=int, nargs=2, default=(256, 256), metavar=("H", "W"))
    parser.add_argument("--wrist-cameras", action="store_true", help="Also record both wrist cameras.")
    parser.add_argument("--wrist-size", type=int, default=128)
    parser.add_argument("--no-video", dest="video", action="store_false", help="Store frames as images, not video.")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="Per-task fraction of episodes in 'val'.")
    parser.add_argument("--seed-start", type=int, default=EVAL_SEED_LIMIT, help=f"First seed (≥ {EVAL_SEED_LIMIT}).")
    parser.add_argument("--max-attempts-per-episode", type=int, default=5)
    parser.add_argument("--keep-failures", action="store_true", help="Also write demonstrations that failed.")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="Simulation processes.")
    parser.add_argument("--resume", action="store_true", help="Continue an interrupted or smaller dataset.")
    parser.add_argument("--durable-every", type=int, default=10,
                        help="Finalize every N episodes: what a kill keeps (--resume goes on from there).")  # fmt: skip
    parser.add_argument("--rerun", type=Path, default=None, help="Save a Rerun .rrd of the first episode written.")
    parser.add_argument("--push-deg", type=float, default=0.0,
                        help="DART-style pushes: std (degrees) of each arm joint's push; the expert recovers and its "
                        "clean action is recorded (0: clean demonstrations).")  # fmt: skip
    parser.add_argument("--environment-state", action="store_true",
                        help="Also record the privileged object pose + goal (10,) as observation.environment_state "
                        "(object tasks; for upper-bound experiments, e.g. ACT consumes it natively).")  # fmt: skip
    parser.add_argument("--action-mode", choices=["joint", "end_effector"], default="joint",
                        help="joint: 16 joint / hand targets (the paper's robot); end_effector: per arm the "
                        "grasp centre's position, rotation vector from home and hand opening (14), mapped by "
                        "IK.")  # fmt: skip
    parser.add_argument("--push-every", type=int, default=60, help="Mean pause (control steps) before each push.")
    parser.add_argument("--push-steps", type=int, default=10, help="Control steps each push is spread over.")
    parser.add_argument("--takeover-policy", default=None, metavar="PRETRAINED_MODEL",
                        help="HG-DAgger-style takeover: this checkpoint drives each episode first (unrecorded), then "
                        "the expert takes over and its recovery is recorded. Use --resume on a copy of the training "
                        "set to aggregate (takeover episodes are counted apart from plain ones).")  # fmt: skip
    parser.add_argument(
        "--takeover-steps",
        type=int,
        nargs=2,
        default=(20, 160),
        metavar=("LO", "HI"),
        help="Steps the takeover policy drives, uniform in [LO, HI] per episode.",
    )
    parser.set_defaults(handler=_run_generate)


def _run_generate(args: argparse.Namespace) -> int:
    from lerobot_saivla.recording.generate import STANDARD_SETS, GeneratorConfig, generate_dataset, parse_task_list

    tasks, counts = parse_task_list(STANDARD_SETS[args.set] if args.set else args.tasks)
    config = GeneratorConfig(
        root=args.root,
        repo_id=args.repo_id,
        tasks=tasks,
        episodes_per_task=args.episodes_per_task,
        episodes_per_suite=counts,
        image_size=tuple(args.image_size),
        wrist_cameras=args.wrist_cameras,
        wrist_size=args.wrist_size,
        video=args.video,
        val_fraction=args.val_fraction,
        seed_start=args.seed_start,
        max_attempts_per_episode=args.max_attempts_per_episode,
        keep_failures=args.keep_failures,
        workers=args.workers,
        resume=args.resume,
        durable_every=args.durable_every,
        rerun_path=args.rerun,
        push_deg=args.push_deg,
        push_every=args.push_every,
        push_steps=args.push_steps,
        takeover_policy=args.takeover_policy,
        takeover_steps=tuple(args.takeover_steps),
        environment_state=args.environment_state,
        action_mode=args.action_mode,
    )
    meta = generate_dataset(config, command=" ".join(["saivla", *sys.argv[1:]]))
    generator = meta["generator"]
    print(
        f"Wrote {len(meta['episodes'])} episodes to {config.root} ({generator['attempts']} attempts, "
        f"{generator['failures']} expert failures"
        + (f", {generator['takeover']['policy_ended']} ended by the policy" if generator.get("takeover") else "")
        + f", {generator['wall_s']:.0f} s); splits: "
        + ", ".join(f"{name} {len(indices)}" for name, indices in meta["splits"].items())
    )
    return 0


def _add_cache_parser(subparsers: argparse._SubParsersAction) -> None:
    cache = subparsers.add_parser(
        "cache",
        help="Stage-A Cerebrum feature cache: build, merge, validate, view.",
        description="Stage A of the paper's two-stage training: cache the frozen Cerebrum's multi-layer features.",
    )
    commands = cache.add_subparsers(dest="cache_command", required=True)
    build = commands.add_parser("build", help="Run the frozen Cerebrum over a dataset and cache its features.")
    build.add_argument("--dataset-root", type=Path, default=None, help="LeRobotDataset v3 folder (local dataset).")
    build.add_argument(
        "--repo-id", default=None, help="The dataset's repo id; without --dataset-root it is loaded from the Hub."
    )
    build.add_argument("--output", required=True, type=Path, help="Cache folder (created; resumed if it exists).")
    build.add_argument(
        "--config",
        type=Path,
        default=None,
        help="The policy's config: a whole train config (configs/policy/*.json) or a checkpoint's config.json.",
    )
    build.add_argument("--cerebrum-model-id", default=None, help="Overrides the config's cerebrum_model_id.")
    build.add_argument("--cerebrum-revision", default=None)
    build.add_argument("--cerebrum-image-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    build.add_argument("--prompt-template", default=None, choices=PROMPT_TEMPLATES)
    build.add_argument("--every-frame", action="store_true", help="Cache every frame (ablations), not the cadence.")
    build.add_argument("--variants", type=int, default=2, help="Augmented prompt variants per call (+ canonical).")
    build.add_argument("--batch-size", type=int, default=8)
    build.add_argument("--num-shards", type=int, default=1)
    build.add_argument("--shard-index", type=int, default=0)
    build.add_argument("--device", default="cpu")
    build.set_defaults(handler=_run_cache_build)
    merge = commands.add_parser("merge", help="Merge finished shard manifests into manifest.json.")
    merge.add_argument("cache_dir", type=Path)
    merge.set_defaults(handler=_run_cache_merge)
    validate = commands.add_parser("validate", help="Check versions, hashes, checksums, shapes, dtypes, NaN/inf.")
    validate.add_argument("cache_dir", type=Path)
    validate.add_argument("--clean", action="store_true",
                          help="Remove temporary files a killed build left (never while a build runs).")  # fmt: skip
    validate.set_defaults(handler=_run_cache_validate)
    view = commands.add_parser("view", help="PNG of random samples: token norms per layer and a PCA of tokens.")
    view.add_argument("cache_dir", type=Path)
    view.add_argument("--output", type=Path, default=None, help="PNG path (default: <cache_dir>/samples.png).")
    view.add_argument("--samples", type=int, default=4)
    view.add_argument("--seed", type=int, default=0)
    view.set_defaults(handler=_run_cache_view)


def _run_cache_build(args: argparse.Namespace) -> int:
    from lerobot_saivla.cache.build import build_cache

    overrides = {
        "cerebrum_model_id": args.cerebrum_model_id,
        "cerebrum_revision": args.cerebrum_revision,
        "cerebrum_image_size": tuple(args.cerebrum_image_size) if args.cerebrum_image_size else None,
        "prompt_template": args.prompt_template,
    }
    from lerobot_saivla.configuration_saivla import load_policy_preset

    config = load_policy_preset(args.config, overrides)
    manifest = build_cache(
        config,
        args.dataset_root,
        args.output,
        repo_id=args.repo_id,
        every_frame=args.every_frame,
        variants=args.variants,
        batch_size=args.batch_size,
        num_shards=args.num_shards,
        shard_index=args.shard_index,
        device=args.device,
    )
    state = "complete" if manifest["complete"] else "incomplete"
    print(
        f"Cache {args.output}: {len(manifest['episodes'])} episodes ({state}), version hash "
        f"{manifest['version_hash'][:12]}, {manifest['big_brain_id']} layers {manifest['layers']}, d = {manifest['d']}"
    )
    if args.num_shards > 1:
        print(f"Shard {args.shard_index + 1}/{args.num_shards} done; run `saivla cache merge {args.output}` after all.")
    return 0


def _run_cache_merge(args: argparse.Namespace) -> int:
    from lerobot_saivla.cache.store import merge_shards

    merged = merge_shards(args.cache_dir)
    print(f"Merged {len(merged['merged_from'])} shards: {len(merged['episodes'])} episodes in {args.cache_dir}.")
    return 0


def _run_cache_validate(args: argparse.Namespace) -> int:
    from lerobot_saivla.cache.validate import validate_cache

    problems = validate_cache(args.cache_dir, clean=args.clean)
    if problems:
        print(f"{args.cache_dir}: {len(problems)} problem(s):", file=sys.stderr)
        for problem in problems:
            print(f"  {problem}", file=sys.stderr)
        return 1
    print(f"{args.cache_dir}: OK")
    return 0


def _run_cache_view(args: argparse.Namespace) -> int:
    from lerobot_saivla.cache.view import view_cache

    path = view_cache(args.cache_dir, args.output or args.cache_dir / "samples.png", args.samples, args.seed)
    print(f"Wrote {path}")
    return 0


def _add_eval_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="Compute-aware evaluation of a checkpoint on the bimanual sim (success, jitter, jerk, FLOPs, SR_cn).",
        description=(
            "Evaluate a LeRobot checkpoint (saivla, ACT, diffusion, ...) over R randomized runs per task with "
            "batched vector envs; resumable (finished episodes are kept in <output-dir>/episodes.jsonl); writes "
            "results.json, results.md and PNG plots."
        ),
    )
    parser.add_argument("--policy-path", required=True, help="Checkpoint folder (…/pretrained_model) or Hub id.")
    parser.add_argument("--revision", default=None, help="Hub revision of --policy-path.")
    parser.add_argument("--output-dir", required=True, type=Path)
    parser.add_argument(
        "--tasks", nargs="+", default=["put_in_pot:0"], help="Suites and task ids, e.g. put_in_pot:0,1 move_by_distance"
    )
    parser.add_argument("--runs", type=int, default=5, help="Randomized runs per task (paper: 5).")
    parser.add_argument("--episodes", type=int, default=10, help="Episodes per task and run.")
    parser.add_argument("--batch-size", type=int, default=2, help="Vector envs per task.")
    parser.add_argument("--image-size", type=int, nargs=2, default=(256, 256), metavar=("H", "W"))
    parser.add_argument("--episode-length", type=int, default=None, help="Horizon override in control steps.")
    parser.add_argument("--seed", type=int, default=0, help="Base seed (seeds stay below 1 000 000).")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--rerun", type=Path, default=None, help="Save a Rerun .rrd of the first episode (main view, executed "
        "deltas, chunk boundaries, Cerebrum calls, saivla's per-dimension probabilities).",
    )  # fmt: skip
    parser.add_argument(
        "--first-success-dir", type=Path, default=None, help="Keep the first successful episode here: an image "
        "strip of the main view (first_success.png), a Rerun recording (first_success.rrd) and which episode it was "
        "(first_success.json).",
    )  # fmt: skip
    parser.add_argument(
        "--policy-override", nargs="+", default=[], metavar="NAME=VALUE", help="Change fields of the checkpoint's "
        "config before the policy is built, e.g. inference settings: reanchor_tolerance=0 ema_alpha=0.5 (values are "
        "JSON; recorded in results.json). Like lerobot-eval's --policy.<name>=<value>.",
    )  # fmt: skip
    parser.set_defaults(handler=_run_eval)


def parse_overrides(pairs: list[str]) -> dict:
    """``["ema_alpha=0.5", "restart_ema=false"]`` → ``{"ema_alpha": 0.5, "restart_ema": False}`` (JSON values,
    else the text)."""
    import json

    overrides = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name:
            raise SystemExit(f"--policy-override expects NAME=VALUE (e.g. ema_alpha=0.5); got {pair!r}.")
        try:
            overrides[name] = json.loads(text)
        except json.JSONDecodeError:
            overrides[name] = text
    return overrides


def _add_ablate_parser(subparsers: argparse._SubParsersAction) -> None:
    from lerobot_saivla.eval.ablation import FACTORS

    parser = subparsers.add_parser(
        "ablate",
        help="One-factor-at-a-time ablation of the paper's grid, evaluated by `saivla eval`.",
        description="Inference-time factors re-evaluate --policy-path with the factor overridden; training-time "
        "factors train one checkpoint per value with lerobot-train (--train-args) and evaluate it. Grid: "
        + "; ".join(f"{name} ({stage}): {', '.join(values)}" for name, (stage, values) in FACTORS.items()),
    )
    parser.add_argument("--factor", required=True, choices=sorted(FACTORS))
    parser.add_argument("--values", nargs="*", default=None, help="Subset of the factor's grid values.")
    parser.add_argument("--policy-path", default=None, help="Base checkpoint (inference-time factors).")
    parser.add_argument("--policy-override", nargs="+", default=[], metavar="NAME=VALUE",
                        help="Settings of the base checkpoint changed for every point before the factor's own "
                        "(e.g. reanchor_tolerance=0); inference-time factors only.")  # fmt: skip
    parser.add_argument("--train-args", default="", help="lerobot-train arguments shared by training-time points.")
    parser.add_argument("--output-dir", required=True, type=Path)
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0"])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--image-size", type=int, nargs=2, default=(256, 256), metavar=("H", "W"))
    parser.add_argument("--episode-length", type=int, default=None)
    parser.set_defaults(handler=_run_ablate)


def _run_ablate(args: argparse.Namespace) -> int:
    import shlex

    from lerobot_saivla.eval.ablation import AblationConfig, run_ablation
    from lerobot_saivla.eval.runner import EvalConfig
    from lerobot_saivla.recording.generate import parse_task_list

    base = EvalConfig(
        policy_path=args.policy_path or "",
        output_dir=args.output_dir,
        suites=parse_task_list(args.tasks)[0],
        runs=args.runs,
        episodes=args.episodes,
        batch_size=args.batch_size,
        image_size=tuple(args.image_size),
        episode_length=args.episode_length,
        policy_overrides=parse_overrides(args.policy_override),
    )
    config = AblationConfig(
        factor=args.factor, base=base, output_dir=args.output_dir, values=args.values,
        train_args=shlex.split(args.train_args),
    )  # fmt: skip
    if config.stage == "inference" and not args.policy_path:
        raise ValueError(f"Factor {args.factor} is applied at inference: give the base checkpoint (--policy-path).")
    if config.stage == "train" and args.policy_override:
        raise ValueError(
            f"--policy-override changes the base checkpoint of inference-time factors; factor {args.factor} trains "
            "its points: put the settings in --train-args as --policy.NAME=VALUE instead."
        )
    run_ablation(config)
    print((args.output_dir / f"ablation_{args.factor}.md").read_text())
    return 0


def _run_eval(args: argparse.Namespace) -> int:
    from lerobot_saivla.eval.runner import EvalConfig, evaluate
    from lerobot_saivla.recording.generate import parse_task_list

    suites, _ = parse_task_list(args.tasks)
    config = EvalConfig(
        policy_path=args.policy_path,
        output_dir=args.output_dir,
        suites=suites,
        runs=args.runs,
        episodes=args.episodes,
        batch_size=args.batch_size,
        image_size=tuple(args.image_size),
        seed=args.seed,
        episode_length=args.episode_length,
        revision=args.revision,
        device=args.device,
        rerun_path=args.rerun,
        first_success_dir=args.first_success_dir,
        policy_overrides=parse_overrides(args.policy_override),
    )
    results = evaluate(config)
    print((Path(args.output_dir) / "results.md").read_text())
    if args.first_success_dir is not None:
        first = results["first_success"]
        print(f"First success: {first['task']} seed {first['seed']} ({first['steps']} steps): {first['strip']}, "
              f"{first['rerun']}" if first else "First success: none of the episodes run succeeded.")  # fmt: skip
    print(f"Reports in {args.output_dir}: results.json, results.md, success.png, jitter_hist.png, latency.png")
    return 0 if results["tasks"] else 1


def _add_meta_parser(subparsers: argparse._SubParsersAction) -> None:
    meta = subparsers.add_parser("meta", help="The dataset's meta/saivla.json: rebuild it after an edit dropped it.")
    commands = meta.add_subparsers(dest="meta_command", required=True)
    rebuild = commands.add_parser(
        "rebuild",
        help="Write meta/saivla.json of a sim dataset from its LeRobot files.",
        description="LeRobot's lerobot-edit-dataset writes a new meta/ with LeRobot's files only. This rebuilds the "
        "sim's part of meta/saivla.json (robot model, state names, camera calibrations, action mode, task prompts) "
        "from the dataset itself; episode seeds and splits are not recoverable.",
    )
    rebuild.add_argument("root", type=Path, help="The dataset folder (LeRobotDataset v3, recorded by the sim).")
    rebuild.add_argument("--force", action="store_true", help="Replace an existing meta/saivla.json.")
    rebuild.set_defaults(handler=_run_meta_rebuild)


def _run_meta_rebuild(args: argparse.Namespace) -> int:
    from lerobot_saivla.recording.meta import rebuild_sim_meta
    from lerobot_saivla.utils.dataset import SAIVLA_META_FILE, SIM_ROBOT_TYPE, load_saivla_meta, write_saivla_meta

    if load_saivla_meta(args.root) is not None and not args.force:
        print(f"{args.root / SAIVLA_META_FILE} exists; pass --force to replace it.", file=sys.stderr)
        return 1
    meta = rebuild_sim_meta(args.root)
    if meta is None:
        print(
            f"{args.root} is not a dataset the sim recorded (meta/info.json robot_type {SIM_ROBOT_TYPE!r} and "
            "tasks from the sim's task table): nothing to rebuild; such datasets need no meta/saivla.json.",
            file=sys.stderr,
        )
        return 1
    path = write_saivla_meta(args.root, meta)
    print(f"Wrote {path}: {len(meta['tasks'])} tasks, cameras {sorted(meta['camera_calibration'])}, "
          f"action mode {meta['action_mode']}")  # fmt: skip
    return 0


def _add_resume_train_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "resume-train",
        help="Print the lerobot-train command that resumes a killed run from its last complete checkpoint.",
        description="LeRobot saves a checkpoint file by file, then moves checkpoints/last: a kill can leave a "
        "partial newest checkpoint or no `last` link. This finds the last complete checkpoint of the run in "
        'OUTPUT_DIR and prints the command that resumes from it: eval "$(saivla resume-train OUTPUT_DIR)".',
    )
    parser.add_argument("output_dir", type=Path, help="The run's --output_dir.")
    parser.set_defaults(handler=_run_resume_train)


def _run_resume_train(args: argparse.Namespace) -> int:
    import shlex

    from lerobot_saivla.utils.checkpoints import last_complete_checkpoint

    if not args.output_dir.is_dir():
        raise ValueError(f"{args.output_dir} does not exist: no run to resume. Start it with lerobot-train "
                         f"--output_dir={args.output_dir} ...")  # fmt: skip
    checkpoint = last_complete_checkpoint(args.output_dir)
    if checkpoint is None:
        raise ValueError(
            f"{args.output_dir} holds no complete checkpoint: the run stopped before its first save finished, so "
            f"nothing finished is lost. Delete {args.output_dir} and start the training again (lerobot-train refuses "
            "an existing --output_dir without --resume)."
        )
    lerobot_train = Path(sys.executable).parent / "lerobot-train"
    config = checkpoint / "pretrained_model" / "train_config.json"
    print(shlex.join([str(lerobot_train), f"--config_path={config}", "--resume=true"]))
    return 0


def _add_export_checkpoint_parser(subparsers: argparse._SubParsersAction) -> None:
    from lerobot_saivla.utils.checkpoints import WEIGHT_DTYPES

    parser = subparsers.add_parser(
        "export-checkpoint",
        help="Copy a lerobot-train checkpoint without machine paths, to commit it and continue the run elsewhere.",
        description="CHECKPOINT (a run's checkpoints/<step> folder) → DESTINATION with the same pretrained_model/ "
        "and training_state/, whose JSON paths under --base become relative to it and whose other machine paths and "
        "Stage-A cache path become null (printed). Continue it on another machine with lerobot-train "
        "--config_path=DESTINATION/pretrained_model/train_config.json --resume=true --policy.cerebrum_cache=CACHE "
        "(and --output_dir if it was cleared), or warm-start from DESTINATION/pretrained_model.",
    )
    parser.add_argument("checkpoint", type=Path, help="The checkpoints/<step> folder (or checkpoints/last).")
    parser.add_argument("destination", type=Path, help="Where to write it (must not exist).")
    parser.add_argument("--base", type=Path, default=Path("."),
                        help="Paths under it are kept, relative to it (default: the current folder).")  # fmt: skip
    parser.add_argument("--weights-only", action="store_true",
                        help="Leave out training_state/ (a finished schedule: nothing to resume).")  # fmt: skip
    parser.add_argument("--weights-dtype", default="float32", choices=WEIGHT_DTYPES,
                        help="Weights' dtype on disk (bf16 / fp16: half the size; loaded as float32).")  # fmt: skip
    parser.set_defaults(handler=_run_export_checkpoint)


def _run_export_checkpoint(args: argparse.Namespace) -> int:
    from lerobot_saivla.utils.checkpoints import export_checkpoint

    cleared = export_checkpoint(args.checkpoint, args.destination, args.base, not args.weights_only,
                                args.weights_dtype)  # fmt: skip
    size = sum(path.stat().st_size for path in args.destination.rglob("*") if path.is_file())
    print(f"Wrote {args.destination} ({size / 1e6:.1f} MB) from {args.checkpoint}.")
    if cleared:
        print("Cleared (machine paths; set them when resuming): " + ", ".join(cleared))
    return 0


def _add_serve_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="Serve saivla (and LeRobot's own policies) to LeRobot's async RobotClient over gRPC.",
        description="LeRobot's async PolicyServer with saivla admitted and its state kept per client episode "
        "(Cerebrum cadence in control steps, executor continued from the step the robot reached; see "
        "lerobot_saivla/serve.py). Clients run `python -m lerobot.async_inference.robot_client --policy_type=saivla "
        "...`. The server unpickles what clients send: keep it on loopback (the default) or a trusted network.",
    )
    parser.add_argument("--host", default="localhost", help="Address to bind (default: localhost, loopback only).")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--fps", type=int, default=30, help="The client's control rate (stamps action times).")
    parser.add_argument("--inference-latency", type=float, default=None,
                        help="Pad each answer to at least this many seconds (LeRobot's default: 1/fps).")  # fmt: skip
    parser.add_argument("--obs-queue-timeout", type=float, default=2.0,
                        help="Seconds an action request waits for an observation.")  # fmt: skip
    parser.set_defaults(handler=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from lerobot_saivla.serve import PolicyServerConfig, serve

    latency = 1.0 / args.fps if args.inference_latency is None else args.inference_latency
    serve(PolicyServerConfig(host=args.host, port=args.port, fps=args.fps, inference_latency=latency,
                             obs_queue_timeout=args.obs_queue_timeout))  # fmt: skip
    return 0


def _add_attach_estimator_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "attach-estimator",
        help="Make a pose-given checkpoint run from pixels: attach a trained environment-state estimator to it.",
        description="A checkpoint trained with observation.environment_state (the sim's object pose and goal) + a "
        "StateEstimator trained to read that state from a camera (`python -m experiments.pose_estimator --save-dir "
        "DIR`, DIR/estimator.safetensors) → one checkpoint (config, weights, processors) whose environment-state "
        "token reads the estimator's reading of the camera: lerobot-eval and `saivla eval` then run it without the "
        "privileged state. The policy's own weights are unchanged.",
    )
    parser.add_argument("checkpoint", type=Path, help="The pose-given checkpoint folder (…/pretrained_model).")
    parser.add_argument("--estimator", type=Path, nargs="+", required=True,
                        help="The estimator's estimator.safetensors; several (trained apart): their ensemble, "
                        "readings averaged.")  # fmt: skip
    parser.add_argument("--output-dir", type=Path, required=True, help="Where to write the attached checkpoint.")
    parser.add_argument("--camera", default=None, help="The camera it reads (default: the checkpoint's first).")
    parser.add_argument(
        "--goal-hold-chunks",
        type=int,
        default=0,
        help="Hold the goal read on an episode's first N chunks (estimator_goal_hold_chunks; 0: off).",
    )
    parser.add_argument("--track-object-in-hand", action="store_true",
                        help="Carry a held object with its hand's grasp centre (estimator_track_object_in_hand; "
                        "end-effector checkpoints).")  # fmt: skip
    parser.add_argument(
        "--decoding",
        choices=DECODINGS,
        default=None,
        help="The executor's decoding of the ternary logits (decoding; default: the checkpoint's).",
    )
    parser.set_defaults(handler=_run_attach_estimator)


def _run_attach_estimator(args: argparse.Namespace) -> int:
    from lerobot_saivla.attach import attach_estimator

    folder = attach_estimator(args.checkpoint, args.estimator, args.output_dir, args.camera, args.goal_hold_chunks,
                              args.track_object_in_hand, args.decoding)  # fmt: skip
    files = ", ".join(map(str, args.estimator))
    print(f"Wrote {folder}: {args.checkpoint} reading the environment state from its camera ({files}).")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="saivla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    _add_cerebrum_parser(subparsers)
    _add_generate_parser(subparsers)
    _add_cache_parser(subparsers)
    _add_eval_parser(subparsers)
    _add_ablate_parser(subparsers)
    _add_demo_parser(subparsers)
    _add_rl_parser(subparsers)
    _add_publish_parser(subparsers)
    _add_meta_parser(subparsers)
    _add_resume_train_parser(subparsers)
    _add_export_checkpoint_parser(subparsers)
    _add_serve_parser(subparsers)
    _add_attach_estimator_parser(subparsers)
    return parser


def _add_demo_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="End-to-end demo: expert data → Stage-A cache → lerobot-train → evaluation → report (offline).",
        description=(
            "Generate expert demonstrations in the bimanual sim, cache the embedded Cerebrum's features (Stage A), "
            "train the fast CPU preset on them with lerobot-train (Stage B), evaluate it with `saivla eval`, "
            "evaluate the shipped pretrained checkpoint on a few unseen seeds (an image strip and a Rerun recording "
            "of its first success) and write report.md / report.json / PNG plots / a Rerun recording of one "
            "episode. About 10 min on a 2-core CPU "
            "(--quick: a few minutes). Resumable: rerun the same command after an interruption."
        ),
    )
    parser.add_argument("--quick", action="store_true", help="Tiny policy, 32² views, a few steps (CI).")
    parser.add_argument("--output-dir", type=Path, default=None, help="Default: outputs/demo (quick: demo_quick).")
    parser.add_argument("--fresh", action="store_true", help="Delete an earlier run in --output-dir first.")
    parser.add_argument("--steps", type=int, default=None, help="Training steps (default 300; quick 20).")
    parser.add_argument("--episodes-per-task", type=int, default=None, help="Expert episodes per task.")
    parser.add_argument("--tasks", nargs="+", default=None, help="Suites and task ids (default put_in_pot:0 "
                        "move_by_distance:0; quick: put_in_pot:0).")  # fmt: skip
    parser.add_argument(
        "--pretrained",
        default=None,
        help="Checkpoint folder or Hub id the pretrained stage "
        "evaluates (default: the shipped pretrained/saivla-bimanual-sim of a source checkout).",
    )
    parser.add_argument("--no-pretrained", action="store_true", help="Skip the pretrained checkpoint's evaluation.")
    parser.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    import dataclasses
    import shutil

    from lerobot_saivla.demo import DemoConfig, run_demo
    from lerobot_saivla.eval.runner import check_policy_path

    config = DemoConfig.quick_profile() if args.quick else DemoConfig()
    changes = {"steps": args.steps, "episodes_per_task": args.episodes_per_task, "tasks": args.tasks,
               "output_dir": args.output_dir}  # fmt: skip
    config = dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    if args.pretrained is not None or args.no_pretrained:
        if args.pretrained is not None and args.no_pretrained:
            raise ValueError("Pass --pretrained <checkpoint> or --no-pretrained, not both.")
        pretrained = None if args.no_pretrained else check_policy_path(args.pretrained)
        config = dataclasses.replace(config, pretrained=pretrained)
    if args.fresh and config.output_dir.exists():
        shutil.rmtree(config.output_dir)
    run_demo(config, command=" ".join(["saivla", *sys.argv[1:]]))
    return 0


def _add_rl_parser(subparsers: argparse._SubParsersAction) -> None:
    from lerobot_saivla.rl import ROLLOUTS, RLConfig

    defaults = RLConfig(policy_path="", output_dir=Path("."))
    parser = subparsers.add_parser(
        "rl",
        help="Cerebellum-only RL fine-tuning in the sim (Cerebrum and Pons frozen), from a BC checkpoint.",
        description=(
            "Fine-tune only the Cerebellum (or its ParaCAT head) of a saivla checkpoint in the bimanual sim with a "
            "clipped factorised policy gradient and a KL penalty to the BC policy (paper Appendix, Cerebellum-only "
            "RL). Rewards: success, progress on the task error, jerk, jitter, GFLOP per chunk. Writes LeRobot "
            "checkpoints (<output-dir>/checkpoints/<iteration>/pretrained_model), rl_log.jsonl and rl_curves.png."
        ),
    )
    parser.add_argument("--policy-path", required=True, help="Behaviour-cloned saivla checkpoint folder.")
    parser.add_argument("--output-dir", required=True, type=Path)
    parser.add_argument("--suite", default=defaults.suite)
    parser.add_argument("--task-ids", type=int, nargs="+", default=defaults.task_ids)
    parser.add_argument("--image-size", type=int, nargs=2, default=defaults.image_size, metavar=("H", "W"))
    parser.add_argument("--head-only", action="store_true", help="Train only the ParaCAT head.")
    parser.add_argument("--rollout", choices=ROLLOUTS, default=defaults.rollout,
                        help="executor: sampled decisions played through the deployed executor (class weights divided "
                             "out); integrate: ±δ sums from the last accepted command.")  # fmt: skip
    for name in ("iterations", "num_envs", "chunks", "epochs", "save_every", "seed"):
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name))
    for name in ("learning_rate", "exploration_temperature", "clip", "kl_coef", "gamma", "reward_success",
                 "reward_progress", "reward_jerk", "reward_jitter", "reward_compute"):  # fmt: skip
        parser.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(defaults, name))
    parser.add_argument("--device", default="cpu")
    parser.set_defaults(handler=_run_rl)


def _run_rl(args: argparse.Namespace) -> int:
    import dataclasses

    from lerobot_saivla.rl import CerebellumRL, RLConfig

    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(RLConfig)}
    log = CerebellumRL(RLConfig(**fields)).run()
    last = log[-1]  # one row per iteration and task: the last task's of the last iteration
    iterations = len({row["iteration"] for row in log})
    kl = "– (no update)" if last["kl"] is None else f"{last['kl']:.4f}"  # None: under two episodes to compare
    print(f"RL done: {iterations} iterations ({len(log)} task rollouts); last rollout (task {last['task_id']}): "
          f"success {last['success']:.2f}, return {last['return']:.3f}, KL {kl}; checkpoints in "
          f"{args.output_dir / 'checkpoints'}")  # fmt: skip
    return 0


def _add_publish_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "publish",
        help="Push a saivla checkpoint folder to the Hugging Face Hub with our model card and an evaluation.",
        description=(
            "Publish a checkpoint folder (the pretrained_model folder lerobot-train writes) as a Hub model repo in "
            "one commit: config.json, model.safetensors, both processors with their state, train_config.json, the "
            "evaluation (`saivla eval` results.json, as eval_results.json and a table in the card) and README.md "
            "(our model card). Safetensors only: a folder with pickled files is refused. Log in first "
            "(`huggingface-cli login`) or set HF_TOKEN."
        ),
    )
    parser.add_argument("checkpoint", type=Path, help="Checkpoint folder (…/checkpoints/<step>/pretrained_model).")
    parser.add_argument("--repo-id", required=True, help="Hub repo id <user or org>/<name>.")
    parser.add_argument("--eval-json", type=Path, default=None, help="`saivla eval` results.json to attach.")
    parser.add_argument("--branch", default=None, help="Push to this branch (created if missing) instead of main.")
    parser.add_argument("--private", action="store_true", help="Create the repo as private.")
    parser.add_argument("--license", default=None, help="License id for the card (default: apache-2.0).")
    parser.add_argument("--tags", nargs="*", default=None, help="Extra card tags (lerobot, saivla, robotics always).")
    parser.add_argument(
        "--stage-dir", type=Path, default=None, help="Write the repo's files here and stop (no upload): a dry run."
    )
    parser.set_defaults(handler=_run_publish)


def _run_publish(args: argparse.Namespace) -> int:
    import json

    from lerobot_saivla.hub import publish_checkpoint, stage_checkpoint

    evaluation = None
    if args.eval_json is not None:
        try:
            evaluation = json.loads(args.eval_json.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"--eval-json {args.eval_json} is not valid JSON ({error}).") from error
    options = {"license": args.license, "tags": args.tags}
    if args.stage_dir is not None:
        names = stage_checkpoint(args.checkpoint, args.stage_dir, args.repo_id, evaluation, **options)
        print(f"Staged {len(names)} files for {args.repo_id} in {args.stage_dir} (not uploaded): {', '.join(names)}")
        return 0
    url = publish_checkpoint(
        args.checkpoint, args.repo_id, evaluation, branch=args.branch, private=args.private or None, **options
    )
    print(f"Published {args.checkpoint} to {url}")
    return 0


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder of LeRobot's videos: errors only, not its banner
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print(f"saivla {args.command}: interrupted; finished work was kept (rerun with --resume).", file=sys.stderr)
        return 130
    except (OSError, ValueError, RuntimeError) as err:
        print(f"saivla {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
