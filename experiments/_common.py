"""The tables of the paper, as the experiment scripts build them: their inputs (synthetic world
or KITTI), the labelled odometry settings of a table (each run by
``raumvo_jax.evaluation.evaluate_checkpoint``), markdown + CSV tables beside the published
numbers, PNG plots, and the line that says where they are.

An experiment script defines a ``CONFIG`` dict and a ``main(argv=None) -> dict`` that calls,
in order, :func:`parse_args`, :func:`prepare` (the synthetic world, its matches and a small
trained model, cached under ``--work``; or ``--kitti ROOT`` with ``--checkpoint``),
:func:`run_modes` / :func:`score`, :func:`write_table`, :func:`plot_trajectories` and
:func:`report`. The scripts whose result is one table of odometry settings hand all of it to
:func:`run_table_experiment`.

Tables are rows ``{"method", "metric", "source", <column>: value}``: ``source`` is ``ours``
or ``paper`` (the published numbers of ``paper_numbers``, shown beside ours when the run is
on KITTI and printed in a separate block on the synthetic world, whose numbers are not
comparable to KITTI's).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import paper_numbers  # noqa: E402

from raumvo_jax import evaluation, odometry  # noqa: E402
from raumvo_jax.eval.tables import (  # noqa: E402
    comparison_csv,
    comparison_markdown,
    rows_from_evaluation,
)
from raumvo_jax.features import cache_folder, default_cache_path  # noqa: E402
from raumvo_jax.outputs import atomic_write_json, atomic_write_text  # noqa: E402

METRICS = paper_numbers.METRICS
METRIC_LABELS = paper_numbers.METRIC_LABELS

# The synthetic world and model the scripts share when no --kitti is given. "smoke" is the
# seconds-long setting of the tests; "cpu_small" gives numbers worth reading on a laptop
# (about an hour: rendering, matching and training once, cached under --work).
WORLDS = {
    "smoke": {"train": [0], "test": [9], "frames": 8, "image_size": (64, 32), "seed": 0, "matcher": "sift",
              "train_config": "smoke", "train_overrides": []},
    "cpu_small": {"train": [0, 1, 2], "test": [9], "frames": 250, "image_size": (192, 64), "seed": 0,
                  "matcher": "sift", "train_config": "cpu_small", "train_overrides": []},
}


def config_path(name: str) -> pathlib.Path:
    """``experiments/configs/NAME.py``: the packaged training config NAME (``raumvo_jax.configs.load`` reads it)."""
    return HERE / "configs" / f"{name}.py"


@dataclasses.dataclass
class Setup:
    """Inputs of an experiment: where the frames, matches, ground truth and models are."""

    root: str                      # KITTI-layout root
    sequences: list[str]           # evaluated sequences
    ground_truth: dict[str, np.ndarray]
    checkpoint: str
    matches: str                   # folder of NN.npz match caches (ROOT/matches: features.cache_folder)
    synthetic: bool
    out: pathlib.Path
    work: pathlib.Path
    progress: bool = True
    models: dict = dataclasses.field(default_factory=dict)
    image_size: tuple = (640, 192)
    train_sequences: list = dataclasses.field(default_factory=list)

    def model(self, which: str):
        """``load_model(checkpoint, which)``, loaded once per setup (its compiled functions kept)."""
        if which not in self.models:
            from raumvo_jax.train import load_model

            self.models[which] = load_model(self.checkpoint, which)
        return self.models[which]

    def open_sequences(self) -> list:
        """The evaluated sequences, opened and checked (``raumvo_jax.evaluation.open_sequences``)."""
        return evaluation.open_sequences(self.root, self.sequences)


def parse_args(name: str, description: str, config: dict, argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=f"experiments/{name}.py", description=description)
    p.add_argument("--kitti", default=None, help="KITTI odometry root: run on real KITTI (needs --checkpoint)")
    p.add_argument("--checkpoint", default=None, help="checkpoint of `raumvo train` (default: train a small one "
                                                      "on the synthetic world)")
    p.add_argument("--seqs", nargs="+", default=None, help="sequences to evaluate (default: the config's)")
    p.add_argument("--world", default=config.get("world", "cpu_small"), choices=sorted(WORLDS),
                   help="synthetic world and training setting when no --kitti is given")
    p.add_argument("--world-root", default=None,
                   help="a synthetic world already rendered and matched (`raumvo synth`, `raumvo match`) instead of "
                        "--world; needs --checkpoint; evaluates its test split unless --seqs")
    p.add_argument("--out", default=None, help=f"results folder (default results/{name})")
    p.add_argument("--work", default=None, help="cache of the synthetic world and model (default results/_work)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.kitti and not args.checkpoint and config.get("needs_checkpoint", True):
        p.error("--kitti needs --checkpoint (a model trained on KITTI by `raumvo train`)")
    if args.world_root and args.kitti:
        p.error("--world-root and --kitti exclude each other")
    if args.world_root and not args.checkpoint and config.get("needs_checkpoint", True):
        p.error("--world-root needs --checkpoint (a model trained on that world by `raumvo train`)")
    args.out = pathlib.Path(args.out or REPO / "results" / name)
    args.work = pathlib.Path(args.work or REPO / "results" / "_work")
    return args


# ----------------------------------------------------------------------------- running

def run_modes(setup: Setup, runs: dict[str, dict], model=None) -> dict[str, evaluation.Report]:
    """Each labelled setting of a table on every sequence of ``setup``: ``{label: Report}``
    (``raumvo_jax.evaluation.evaluate_checkpoint``: odometry and KITTI metrics, no depth).

    runs: ``{label: {"which": "raumvo" | "simple_mono_vo", **OdometrySettings fields}}``;
    ``model`` (a ``raumvo_jax.train.Model``) replaces the checkpoint's when given.
    Trajectories go to ``setup.out / "trajectories" / label``.
    """
    sequences = setup.open_sequences()
    out = {}
    for label, spec in runs.items():
        spec = dict(spec)
        which = spec.pop("which", "raumvo")
        settings = evaluation.EvaluationSettings(odometry=odometry.OdometrySettings(**spec), depth=False)
        if setup.progress:
            print(f"  {label}: sequences {', '.join(setup.sequences)} ({settings.odometry.mode}, F2F start "
                  f"{settings.odometry.f2f_init})", flush=True)
        out[label] = evaluation.evaluate_checkpoint(model if model is not None else setup.model(which), sequences,
                                                    settings, matches=setup.matches, progress=setup.progress)
        out[label].save(setup.out / "trajectories" / label, timestamps=False)
    return out


def score(setup: Setup, trajectories: dict[str, np.ndarray]) -> dict:
    """``raumvo_jax.eval.evaluate`` (7-DoF alignment, the paper's) of {seq: T_w_cam}."""
    from raumvo_jax.eval import evaluate

    return evaluate({k: setup.ground_truth[k] for k in trajectories}, trajectories, align="7dof")


def score_runs(reports: dict[str, evaluation.Report]) -> dict[str, dict]:
    """``{label: metrics.json dict}`` of :func:`run_modes`'s reports (``Report.kitti``)."""
    return {label: report.kitti() for label, report in reports.items()}


# ----------------------------------------------------------------------------- tables

def columns_for(setup_or_sequences, evaluation: dict | None = None) -> list[str]:
    """Sequence columns, then ``train_avg`` (when any of KITTI's 00-08 is there) and ``total_avg``.

    A synthetic world's names are not KITTI's split (its 06-08 may be test sequences): no
    ``train_avg`` there.
    """
    synthetic = isinstance(setup_or_sequences, Setup) and setup_or_sequences.synthetic
    seqs = setup_or_sequences.sequences if isinstance(setup_or_sequences, Setup) else list(setup_or_sequences)
    cols = list(seqs)
    if len(seqs) > 1:
        if not synthetic and (evaluation is None or evaluation.get("train_avg") is not None):
            if any(s in paper_numbers.SEQUENCES[:9] for s in seqs):
                cols.append("train_avg")
        cols.append("total_avg")
    return cols


def rows_from_paper(table: dict, methods: dict[str, str], columns, metrics=METRICS) -> list[dict]:
    """Rows of published numbers: ``methods`` maps the table's key to the printed name.

    ``columns`` are matched against the paper's (00-10 + averages, or 09-10); a column the
    paper has not got is left empty.
    """
    rows = []
    for key, printed in methods.items():
        entry = table[key]
        width = len(next(iter(entry.values())))
        paper_cols = paper_numbers.MAIN_COLUMNS if width == len(paper_numbers.MAIN_COLUMNS) else paper_numbers.TEST_COLUMNS
        for metric in metrics:
            if metric not in entry:
                continue
            row = {"method": printed, "metric": metric, "source": "paper"}
            for col in columns:
                row[col] = entry[metric][paper_cols.index(col)] if col in paper_cols else None
            rows.append(row)
    return rows


def paper_rows_for(setup: Setup, table: dict, methods: dict[str, str], metrics=METRICS):
    """The published rows for an experiment: ``(inline_rows, block)``.

    On KITTI the paper's numbers share our columns (same sequences): they come back as
    ``inline_rows``. On the synthetic world they are not comparable: they come back as a
    separate ``block = (paper_columns, rows)`` for :func:`write_table`.
    """
    if setup.synthetic:
        width = len(next(iter(next(iter(table.values())).values())))
        cols = paper_numbers.MAIN_COLUMNS if width == len(paper_numbers.MAIN_COLUMNS) else paper_numbers.TEST_COLUMNS
        return [], (list(cols), rows_from_paper(table, methods, cols, metrics))
    rows = rows_from_paper(table, methods, columns_for(setup), metrics)
    # The paper's averages are over 00-08 and 00-10: beside ours only when we ran the same set.
    same = {"train_avg": set(paper_numbers.SEQUENCES[:9]) <= set(setup.sequences),
            "total_avg": set(paper_numbers.SEQUENCES) == set(setup.sequences)}
    for row in rows:
        for col, ok in same.items():
            if col in row and not ok:
                row[col] = None
    return rows, None


def write_table(out: pathlib.Path, stem: str, title: str, columns, rows, block=None, notes=()) -> list[str]:
    """``out/stem.md`` and ``out/stem.csv``; ``block = (columns, rows)`` is shown after ours
    under its own header (the paper's KITTI numbers beside a synthetic run)."""
    out.mkdir(parents=True, exist_ok=True)
    text = f"# {title}\n\n" + comparison_markdown(columns, rows)
    all_rows, all_cols = list(rows), list(columns)
    if block is not None:
        block_cols, block_rows = block
        text += "\nPublished in the paper (KITTI; not comparable with a synthetic run):\n\n"
        text += comparison_markdown(block_cols, block_rows)
        all_rows += list(block_rows)
        all_cols += [c for c in block_cols if c not in all_cols]
    for note in notes:
        text += f"\n{note}\n"
    md, cs = out / f"{stem}.md", out / f"{stem}.csv"
    atomic_write_text(md, text)
    atomic_write_text(cs, comparison_csv(all_cols, all_rows))
    return [str(md), str(cs)]


def write_json(out: pathlib.Path, stem: str, payload: dict) -> str:
    path = out / f"{stem}.json"
    atomic_write_json(path, payload, sort_keys=False)
    return str(path)


def report(name: str, paths, started: float) -> None:
    print(f"{name}: done in {time.time() - started:.0f} s; results:")
    for p in paths:
        print(f"  {p}")


def write_scores_table(setup: Setup, stem: str, title: str, scores: dict[str, dict], labels, paper_table: dict,
                       paper_rows: dict[str, str], metrics=METRICS, notes=()) -> list[str]:
    """The experiment's main table: one block of rows per label of ours (in ``labels``
    order), then the paper's rows of ``paper_table`` named by ``paper_rows`` (beside ours on
    KITTI, as their own block on the synthetic world: :func:`paper_rows_for`); ``notes``
    (markdown) follow in the ``.md``."""
    columns = columns_for(setup)
    rows = [r for label in labels for r in rows_from_evaluation(label, scores[label], columns, metrics)]
    inline, block = paper_rows_for(setup, paper_table, paper_rows, metrics)
    return write_table(setup.out, stem, title, columns, rows + inline, block=block, notes=notes)


def depth_by_run(setup: Setup, runs: dict[str, dict]) -> dict[str, dict[str, dict | None]]:
    """``{label: {sequence: {scaling: scores} or None}}``: the depth errors of each run's
    checkpoint (``runs[label]["which"]``, each scored once) on every sequence of ``setup``,
    None for a sequence without ground-truth depth (KITTI here; the synthetic world has its
    ``depth/`` folders): ``raumvo_jax.evaluation.evaluate_depth`` (all frames, Monodepth2's
    range, per-image and per-sequence median scaling)."""
    sequences = setup.open_sequences()
    by_which: dict[str, dict] = {}
    out = {}
    for label, spec in runs.items():
        which = spec.get("which", "raumvo")
        if which not in by_which:
            by_which[which] = evaluation.evaluate_depth(setup.model(which), sequences)
        out[label] = by_which[which]
    return out


def depth_table(depth: dict[str, dict[str, dict | None]]) -> str:
    """Markdown of :func:`depth_by_run`'s result: one row per sequence, run and scaling
    (``raumvo_jax.eval.format_depth_table``); a line "no ground truth" names the sequences
    without ground-truth depth."""
    from raumvo_jax.eval import format_depth_table

    rows = {f"{name} {label}": scores for label, per_seq in depth.items() for name, scores in per_seq.items()
            if scores is not None}
    missing = sorted({name for per_seq in depth.values() for name, scores in per_seq.items() if scores is None})
    text = "Depth of each run's checkpoint (Eigen et al.'s errors, 0.001-80 m, no crop):\n\n"
    text += format_depth_table(rows) if rows else ""
    if missing:
        text += f"\nDepth: no ground truth for sequence(s) {', '.join(missing)}.\n"
    return text


def run_table_experiment(name: str, description: str, config: dict, paper_table: dict, title: str, argv=None, *,
                         extra_tables=None) -> dict:
    """The whole of an experiment that compares odometry settings in one table.

    parse ``argv`` -> :func:`prepare` -> :func:`run_modes` over ``config["runs"]`` -> score
    (7-DoF) -> ``results/NAME/NAME.{md,csv}`` with the paper's rows ``config["paper_rows"]``
    of ``paper_table`` -> ``extra_tables(setup, results) -> [paths]`` (optional, e.g. solver
    diagnostics) -> one trajectory PNG per sequence -> ``NAME.json`` -> the printed list of
    paths. ``title`` may hold ``{where}`` ("synthetic world" or "KITTI"); ``config`` may name
    ``"metrics"`` (default: all of :data:`METRICS`) and ``"depth": True``: then the depth errors
    of each run's checkpoint (:func:`depth_by_run`) follow the odometry table in ``NAME.md``
    (:func:`depth_table`) and go to ``NAME.json`` under ``"depth"``.

    Returns ``{"scores": {label: evaluate dict}, "paths": [...], "reports": {label: Report},
    "results": {label: {seq: OdometryResult}}, "depth": depth_by_run's dict or None}``.
    """
    started = time.time()
    args = parse_args(name, description, config, argv)
    setup = prepare(args, config, kitti_sequences=config["kitti_sequences"])
    reports = run_modes(setup, config["runs"])
    results = {label: report.results for label, report in reports.items()}
    scores = score_runs(reports)
    depth = depth_by_run(setup, config["runs"]) if config.get("depth") else None
    where = "synthetic world" if setup.synthetic else "KITTI"
    paths = write_scores_table(setup, name, title.format(where=where), scores, config["runs"], paper_table,
                               config["paper_rows"], config.get("metrics", METRICS),
                               notes=() if depth is None else (depth_table(depth),))
    if extra_tables is not None:
        paths += extra_tables(setup, results)
    paths += plot_trajectories(setup, {label: report.trajectories for label, report in reports.items()}, name)
    record = {"scores": scores, "runs": config["runs"], "fallbacks": {label: r.counts for label, r in reports.items()}}
    if depth is not None:
        record["depth"] = depth
    paths.append(write_json(setup.out, name, record))
    report(name, paths, started)
    return {"scores": scores, "paths": paths, "reports": reports, "results": results, "depth": depth}


def run_script(main) -> None:
    """``main()`` as a command: bad input (a missing file, a malformed world or checkpoint) ends
    in one line on stderr and exit status 2, not a traceback."""
    from raumvo_jax.data import DataError

    try:
        main()
    except (FileNotFoundError, NotADirectoryError, DataError, ValueError) as exc:
        print(f"{pathlib.Path(sys.argv[0]).name}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


# ----------------------------------------------------------------------------- inputs

def _ground_truth(option: str, root: str, sequences) -> dict[str, np.ndarray]:
    """``{name: T_w_cam}`` from ``ROOT/poses/NN.txt``; a missing file is named with ``option``."""
    from raumvo_jax.eval import read_kitti_poses

    gt = {}
    for name in sequences:
        path = os.path.join(root, "poses", f"{name}.txt")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{option} {root}: no ground truth {path} for sequence {name}")
        gt[name] = read_kitti_poses(path)
    return gt


def prepare(args: argparse.Namespace, config: dict, kitti_sequences, need_checkpoint: bool = True) -> Setup:
    """Check and gather every input before work starts.

    ``--kitti ROOT``: sequences (default ``kitti_sequences``), their ground truth
    (``ROOT/poses/NN.txt``), match caches (``ROOT/matches/NN.npz``, needed by the F2F / PnP
    modes) and ``--checkpoint``. ``--world-root ROOT``: a synthetic world rendered and matched
    beforehand (its test split, or ``--seqs``) with ``--checkpoint``. Otherwise the synthetic
    world named by ``--world``:
    rendered, matched and a small model trained once into ``--work`` (reused by later runs
    and by the other scripts).
    """
    from raumvo_jax.eval import read_kitti_poses

    progress = not args.no_progress
    if args.kitti:
        root = os.fspath(args.kitti)
        seqs = list(args.seqs or kitti_sequences)
        gt = _ground_truth("--kitti", root, seqs)
        return Setup(root=root, sequences=seqs, ground_truth=gt,
                     checkpoint=None if args.checkpoint is None else os.fspath(args.checkpoint),
                     matches=str(cache_folder(root)), synthetic=False, out=args.out, work=args.work,
                     progress=progress, train_sequences=list(paper_numbers.SEQUENCES[:9]))
    if getattr(args, "world_root", None):
        from raumvo_jax.data import DataError, split_names

        root = os.fspath(args.world_root)
        if not os.path.isfile(os.path.join(root, "synth.json")):
            raise FileNotFoundError(f"--world-root {root}: no synth.json (not a world of `raumvo synth`)")
        seqs = list(args.seqs or split_names(root, "test"))
        gt = _ground_truth("--world-root", root, seqs)
        from raumvo_jax.train.checkpoint import read_run_config

        checkpoint = None if args.checkpoint is None else os.fspath(args.checkpoint)
        size = tuple(read_run_config(checkpoint)["data"]["image_size"]) if checkpoint else (640, 192)
        try:
            train_sequences = split_names(root, "train")
        except DataError:  # a world of test sequences only: the table experiments need none
            train_sequences = []
        return Setup(root=root, sequences=seqs, ground_truth=gt, checkpoint=checkpoint,
                     matches=str(cache_folder(root)), synthetic=True, out=args.out, work=args.work,
                     progress=progress, image_size=size, train_sequences=train_sequences)
    world = WORLDS[args.world]
    root, checkpoint = prepare_synthetic(args.work / args.world, world, progress=progress,
                                         checkpoint=args.checkpoint, need_checkpoint=need_checkpoint)
    seqs = list(args.seqs or [f"{i:02d}" for i in world["test"]])
    gt = {name: read_kitti_poses(os.path.join(root, "poses", f"{name}.txt")) for name in seqs}
    return Setup(root=root, sequences=seqs, ground_truth=gt, checkpoint=checkpoint,
                 matches=str(cache_folder(root)), synthetic=True, out=args.out, work=args.work,
                 progress=progress, image_size=tuple(world["image_size"]),
                 train_sequences=[f"{i:02d}" for i in world["train"]])


def prepare_synthetic(work: pathlib.Path, world: dict, *, progress: bool = True, checkpoint=None,
                      need_checkpoint: bool = True) -> tuple[str, str | None]:
    """Render, match and (unless ``checkpoint`` is given) train once; reused from ``work``."""
    from raumvo_jax.data import prepare_world
    from raumvo_jax.evaluation import train_small
    from raumvo_jax.features import match_world

    root = work / "world"
    prepare_world(root, world["train"], world["test"], world["frames"], world["image_size"], world["seed"],
                  progress=progress)
    names = [f"{i:02d}" for i in list(world["train"]) + list(world["test"])]
    match_world(root, names, world["image_size"], world["matcher"], progress=progress)
    if checkpoint is None and need_checkpoint:
        checkpoint = work / "checkpoint"
        train_small(root, checkpoint, [f"{i:02d}" for i in world["train"]], config_path(world["train_config"]),
                    overrides=world["train_overrides"], image_size=world["image_size"], progress=progress)
    return str(root), None if checkpoint is None else str(checkpoint)


def image_size(setup: "Setup") -> tuple[int, int]:
    """The network input size (W, H) the experiment trains at."""
    return tuple(setup.image_size)


def training_batches(setup: "Setup", train_config: dict, count: int, seed: int) -> list[dict]:
    """``count`` training batches of the setup's training sequences, deterministic in ``seed``
    (the data loader's randomness is a function of seed, epoch and sample): the same list
    for every run of an ablation."""
    from raumvo_jax import data
    from raumvo_jax.features import load_match_cache

    names = setup.train_sequences or setup.sequences
    seqs = [data.open_kitti_sequence(setup.root, n) for n in names]
    caches = [load_match_cache(default_cache_path(setup.root, n, setup.matches)) for n in names]
    d, t = train_config["data"], train_config["train"]
    batch_size = int(t["batch_size"])
    loader = data.TripletLoader(seqs, batch_size=batch_size, image_size=tuple(d["image_size"]),
                                samples_per_epoch=max(batch_size, count * batch_size), seed=seed,
                                augment=bool(d["augment"]), flip=bool(d["flip"]), matches=caches,
                                max_matches=int(d["max_matches"]), confidence_threshold=float(d["match_threshold"]),
                                num_workers=1)
    out = []
    with loader:
        for batch in loader.epoch():
            out.append(batch)
            if len(out) == count:
                break
    return out


def plot_trajectories(setup: Setup, trajectories: dict[str, dict[str, np.ndarray]], stem: str) -> list[str]:
    """One top-view PNG per sequence: ground truth and every labelled estimate, each
    7-DoF aligned as it was scored (``eval.evaluate_sequence_detailed``)."""
    import warnings

    from raumvo_jax.eval import EvaluationNotice, evaluate_sequence_detailed
    from raumvo_jax.eval import plot_trajectories as plot

    setup.out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in setup.sequences:
        gt = setup.ground_truth[name]
        estimates, reference = {}, None
        for label, per_seq in trajectories.items():
            if name not in per_seq:
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", EvaluationNotice)  # already said once when scored
                detail = evaluate_sequence_detailed(gt, per_seq[name], align="7dof")
            estimates[label] = detail.T_w_pred
            reference = detail.T_w_gt
        if reference is None:
            continue
        title = f"sequence {name} ({'synthetic' if setup.synthetic else 'KITTI'}, 7-DoF aligned)"
        paths.append(plot(reference, estimates, setup.out / f"{stem}_{name}.png", title=title))
    return paths
