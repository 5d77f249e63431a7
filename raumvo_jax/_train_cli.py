"""``raumvo train``: train (or resume) a run from a config, with the per-epoch odometry.

The command line layer joins training (:mod:`raumvo_jax.train`) and odometry
(:mod:`raumvo_jax.evaluation`); ``--config`` is a packaged config name or a config file,
``--config.a.b=value`` overrides are parsed by the field's type (:mod:`raumvo_jax.configs`).
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True,
                        help="a packaged config (paper, cpu_small, smoke) or a .py file defining get_config()")
    parser.add_argument("--data", required=True, help="KITTI-layout data root (matches read from ROOT/matches/)")
    parser.add_argument("--workdir", required=True, help="run folder: config.json, metrics, checkpoints (resumed)")
    parser.add_argument("--overwrite", action="store_true", help="replace a run made with another config")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--distributed", action="store_true",
                        help="one of several processes (hosts) of one run: jax.distributed.initialize() with "
                             "JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID or the cluster's settings")
    parser.set_defaults(overrides=[])
    parser.epilog = "Config overrides: --config.KEY=VALUE (e.g. --config.train.batch_size=8), any number."
    # argparse cannot declare '--config.*' options: collect them from the unknown arguments.
    parse_known = parser.parse_known_args

    def parse_args(args=None, namespace=None):
        ns, rest = parse_known(args, namespace)
        bad = [a for a in rest if not a.startswith("--config.")]
        if bad:
            parser.error(f"unrecognized arguments: {' '.join(bad)}")
        ns.overrides = rest
        return ns

    parser.parse_args = parse_args


def run(args) -> int:
    """Check the config (and that it fits the machine), lock ``--workdir``, train, plot."""
    import contextlib

    from raumvo_jax import configs
    from raumvo_jax.evaluation import train_evaluated
    from raumvo_jax.train import distributed
    from raumvo_jax.train._lock import hold_run_folder
    from raumvo_jax.train.loop import plot_run
    from raumvo_jax.train.preflight import check_run

    config = configs.load(args.config, args.overrides)
    from raumvo_jax._paths import check_outputs

    check_outputs({"--workdir": args.workdir}, {"--data": args.data, "config data.matches": config.data.matches,
                                                "--config": args.config if args.config.endswith(".py") else None})
    if args.distributed:
        distributed.initialize()  # before jax sees its devices (check_run)
    check_run(config, configs.source_of(args.config))
    primary = distributed.is_primary()
    with hold_run_folder(args.workdir) if primary else contextlib.nullcontext():  # one run per folder
        summary = train_evaluated(config, args.data, args.workdir, overwrite=args.overwrite,
                                  progress=not args.no_progress)
        if primary:
            summary["plots"] = plot_run(args.workdir)
    if primary:
        print(json.dumps(summary))
    return 0


def resume_hint(args) -> str:
    """Where a stopped run goes on (``raumvo`` prints it after ``interrupted`` / ``terminated``)."""
    import os

    from raumvo_jax.train.checkpoint import latest_step

    step = latest_step(args.workdir, "latest") if os.path.isdir(args.workdir) else None
    if step is None:
        return f"no checkpoint in {args.workdir} yet: the same command starts the run again"
    return (f"the same command resumes from step {step} "
            f"({os.path.join(args.workdir, 'checkpoints', 'latest')}; later steps are trained again)")
