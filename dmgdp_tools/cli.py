"""`dmgdp`: train, evaluate, export and serve DMGDP policies (`dmgdp COMMAND --help` for each).

Serving commands (eval MODEL.onnx, closed-loop, collect --model, bench inference|ros|closed-loop|ood)
run without torch; training commands (train, eval CHECKPOINT, export, toy, sweep, report,
upgrade-checkpoint, stamp-bounds, calibrate-ood, bench train-step) need the [train] extra."""

from __future__ import annotations

import argparse
import sys

from . import commands_learn, commands_serve

# Each command imports what it needs inside its handler: the CLI itself loads no torch, Gymnasium,
# ROS or Ray, so a robot install (no torch) runs the serving commands and `--help` is instant.


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmgdp", description=__doc__, allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True)
    for add_arguments in commands_learn.COMMANDS + commands_serve.COMMANDS:
        add_arguments(sub)
    bench = sub.add_parser("bench", help="benchmarks (last line: one JSON object)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    for add_arguments in commands_learn.BENCHES + commands_serve.BENCHES:
        add_arguments(bsub)
    for command in [*sub.choices.values(), *bsub.choices.values()]:
        command.allow_abbrev = False  # a prefix of a flag is no flag: `--out` never stands for `--out-dir`
    return parser


# Which extra provides a module a command needs (a robot install has [ros,sim] and no torch).
EXTRAS = {"torch": "train", "ray": "train", "tensorboard": "train", "onnx": "train", "tqdm": "train",
          "matplotlib": "train", "yaml": "train", "gymnasium": "sim", "minari": "sim", "mujoco": "sim",
          "imageio": "sim", "rosbags": "sim", "gymnasium_robotics": "sim", "rclpy": "ros"}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ModuleNotFoundError as exc:
        # A robot install has no torch: serving commands never import it, training ones say what they need.
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"dmgdp {args.command}: needs the [{extra}] extra ({exc.name} is not installed): "
              f"pip install 'dmgdp[{extra}]'", file=sys.stderr)
        return 2
    except (ValueError, FileExistsError) as exc:  # every dmgdp error (dataset, checkpoint, model, export) is a ValueError
        print(f"dmgdp {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
