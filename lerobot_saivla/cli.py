"""The ``saivla`` command: the package's own tools for what LeRobot has no command for.

Subcommands:
    cerebrum   run the frozen Cerebrum once on an image and an instruction and print per-layer feature shapes.
"""

from __future__ import annotations

import argparse
import os
import sys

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="saivla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    _add_cerebrum_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except (OSError, ValueError) as err:
        print(f"saivla {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
