"""The ``saivla`` command: the package's own tools for what LeRobot has no command for.

Subcommands:
    cerebrum   run the frozen Cerebrum once on an image and an instruction and print per-layer feature shapes.
    generate   write expert demonstrations of the bimanual sim as a LeRobotDataset v3 (fast, no real-time pacing).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID
from lerobot_saivla.cerebrum.prompts import PROMPT_TEMPLATES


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
    parser.add_argument("--rerun", type=Path, default=None, help="Save a Rerun .rrd of the first episode written.")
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
        rerun_path=args.rerun,
    )
    meta = generate_dataset(config, command=" ".join(["saivla", *sys.argv[1:]]))
    generator = meta["generator"]
    print(
        f"Wrote {len(meta['episodes'])} episodes to {config.root} ({generator['attempts']} attempts, "
        f"{generator['failures']} expert failures, {generator['wall_s']:.0f} s); splits: "
        + ", ".join(f"{name} {len(indices)}" for name, indices in meta["splits"].items())
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="saivla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    _add_cerebrum_parser(subparsers)
    _add_generate_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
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
