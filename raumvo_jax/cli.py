"""The ``raumvo`` command: an argparse front end, no logic.

Errors caused by the input (missing files, malformed data, bad options) are
printed as one line with exit code 2; set ``RAUMVO_DEBUG=1`` for the traceback.

Each subcommand lives beside the code it drives, in a module that defines
``add_arguments(parser)`` and ``run(args) -> int``; it is imported only when
that subcommand runs, so ``raumvo --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from raumvo_jax._version import __version__

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("raumvo_jax.data._cli", "render a synthetic KITTI-like dataset (images, depth, poses) in the KITTI layout"),
    "match": ("raumvo_jax.features._cli", "match consecutive frames of KITTI-layout sequences into a match cache"),
    "train": ("raumvo_jax._train_cli", "train the depth and pose networks (two phases: Simple-Mono-VO, RAUM-VO) from a config"),
    "odometry": ("raumvo_jax._odometry_cli", "run a checkpoint over sequences: trajectories (KITTI + TUM) and diagnostics"),
    "evaluate": ("raumvo_jax.eval._cli", "KITTI odometry metrics (t_err, r_err, ATE, RPE), tables and plots of predicted trajectories"),
    "demo": ("raumvo_jax.demo", "the whole pipeline on a small synthetic world in minutes: table and plot"),
}


class UserError(Exception):
    """An error caused by the user's input: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="raumvo",
        description="RAUM-VO in JAX: unsupervised monocular visual odometry with F2F rotation adjustment.",
    )
    parser.add_argument("--version", action="version", version=f"raumvo-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        # Arguments are added lazily (see main) so that --help lists commands without importing them.
        p.set_defaults(_name=name)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] in COMMANDS:
        module = importlib.import_module(COMMANDS[argv[0]][0])
        sub = argparse.ArgumentParser(prog=f"raumvo {argv[0]}", description=COMMANDS[argv[0]][1])
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        try:
            return int(module.run(args) or 0)
        except (UserError, FileNotFoundError, ValueError) as exc:
            if os.environ.get("RAUMVO_DEBUG"):
                raise
            print(f"raumvo {argv[0]}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"raumvo {argv[0]}: interrupted", file=sys.stderr)
            return 130
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
