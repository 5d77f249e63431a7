"""The two-phase training loop: ``train(config, data_root, workdir, *, evaluate=None) -> summary dict``.

Per epoch (``train.samples_per_epoch`` triplets drawn with replacement), in named steps:

- :func:`train_epoch`: the jitted step of the current phase over the loader's batches
  (data-parallel over the devices; the metrics fetched every ``train.log_every`` steps);
  the epoch means of every metric over the steps whose loss and gradients were finite (a
  skipped step is counted, not averaged; more than ``train.max_skipped_fraction`` of them
  in an epoch stops the run with a TrainingError);
- :func:`adjust_learning_rate`: halve after ``optim.plateau_patience`` epochs without a
  lower mean loss (the optimizer's rule, :mod:`raumvo_jax.train.plateau`, whose state is in
  ``opt_state``);
- :func:`evaluate_epoch`: the caller's ``evaluate(model, phase) -> dict`` (odometry on the
  training sequences; ``raumvo_jax.evaluation`` builds it), every ``eval.every`` epochs;
- :func:`save_best`: checkpoints ``latest`` always, the best of each phase as
  ``simple_mono_vo`` / ``raumvo``;
- :func:`switch_phase`: ``train.phase2_mode`` "epoch" (at ``phase2_epoch``) or "plateau"
  (of the photometric loss, after ``phase2_min_epochs``).

Resume: ``RUN/checkpoints/latest`` holds the state (the learning-rate plateau's in
``opt_state``), the loader position, the phase-switch state and the partial sums of the running epoch,
so a run stopped after any checkpoint and started again with the same
config ends with the same parameters as a run never stopped.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
from typing import Callable

import jax

from raumvo_jax import configs
from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.train import distributed
from raumvo_jax.train._matched import check_matched_pairs
from raumvo_jax.train.checkpoint import (discard_after, latest_step, restore_checkpoint, save_checkpoint,
                                         write_run_config)
from raumvo_jax.train.crash_points import crash_point
from raumvo_jax.train.plateau import plateau_update
from raumvo_jax.train.state import choose_conv_backend, create_train_state, learning_rate
from raumvo_jax.train.step import make_mesh, make_train_step, replicate, shard_batch

__all__ = ["train", "TrainingError", "open_training_data", "train_epoch", "adjust_learning_rate", "evaluate_epoch",
           "save_best", "switch_phase", "plot_run"]


class TrainingError(ValueError):
    """Bad input found before training starts, or a run that cannot go on (one line)."""


# ----------------------------------------------------------------------------- data
def open_training_data(data_config, eval_config, data_root, *, need_matches: bool):
    """``(train sequences, match caches or None, eval sequences)`` of a data root, checked up front.

    data_config / eval_config: the config's ``data`` and ``eval`` sections. The caches (one
    per training sequence, in order) come from ``data.matches`` (default ``ROOT/matches``);
    ``need_matches`` makes a missing one an error, else a missing one drops them all. With
    ``data.matcher`` set, a cache made by another matcher is refused (one line naming the cache).
    """
    from raumvo_jax.data import DataError, open_kitti_sequence, split_names

    root = os.fspath(data_root)
    if not os.path.isdir(root):
        raise TrainingError(f"data root not found: {root}")
    try:
        names = data_config.train_sequences or split_names(root, "train")
    except DataError as exc:
        raise TrainingError(f"{root}: no training sequences ({exc})") from None
    stride = data_config.stride
    try:
        sequences = [open_kitti_sequence(root, n, stride=stride) for n in names]
    except (DataError, FileNotFoundError) as exc:
        raise TrainingError(str(exc)) from None
    caches = None
    from raumvo_jax.features.cache import cache_folder, default_cache_path, load_match_cache

    folder = os.fspath(cache_folder(root, data_config.matches))
    if need_matches or os.path.isdir(folder):
        matcher = data_config.matcher
        expect = {"matcher": matcher} if matcher else None
        build = f"raumvo match --data {root} --seqs {{}}" + (f" --matcher {matcher}" if matcher else "")
        caches = []
        for seq in sequences:
            path = os.fspath(default_cache_path(root, seq.name, folder))
            if not os.path.isfile(path):
                if need_matches:
                    raise TrainingError(f"{path}: no match cache for sequence {seq.name} (the rotation loss needs "
                                        f"it; build it with '{build.format(seq.name)}')")
                caches = None
                break
            try:
                caches.append(load_match_cache(path, expect=expect, sequence=seq))  # stale: refused
            except ValueError as exc:  # another matcher's cache (config data.matcher), or not a cache
                raise TrainingError(f"{exc} (config data.matcher {matcher!r})" if matcher else str(exc)) from None
    eval_names = eval_config.sequences or names
    eval_sequences = [s for s in sequences if s.name in eval_names]
    try:
        eval_sequences += [open_kitti_sequence(root, n, stride=stride) for n in eval_names
                           if n not in {s.name for s in sequences}]
    except (DataError, FileNotFoundError) as exc:
        raise TrainingError(f"config eval.sequences {list(eval_names)}: {exc}") from None
    return sequences, caches, eval_sequences


# ----------------------------------------------------------------------------- run folder
def _prepare_workdir(workdir: pathlib.Path, config, overwrite: bool) -> bool:
    """Create or check the run folder; True when a checkpoint to resume from exists."""
    path = workdir / "config.json"
    text = configs.to_json(config)
    if path.is_file():
        saved = configs.read_json(path)  # a run from before a key was added gets its default
        if configs.to_json(saved) != text:
            if not overwrite:
                a, b = configs.flatten(saved), configs.flatten(config)
                diff = sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))
                raise TrainingError(f"{workdir}: holds a run with another config (differs in {', '.join(diff[:5])}"
                                    f"{' ...' if len(diff) > 5 else ''}); use another --workdir or --overwrite")
            import shutil

            for name in ("checkpoints", "metrics_steps.jsonl", "metrics_epochs.jsonl"):
                target = workdir / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
    elif (workdir / "checkpoints").exists() and not overwrite:
        raise TrainingError(f"{workdir}: holds checkpoints but no config.json; use another --workdir or --overwrite")
    workdir.mkdir(parents=True, exist_ok=True)
    write_run_config(workdir, config)
    return latest_step(workdir, "latest") is not None


def _truncate_log(path: pathlib.Path, key: str, last: int) -> None:
    """Keep the records of ``path`` (JSON lines) whose ``key`` is at most ``last``, one per ``key``
    (the last written) in ``key`` order; drop the rest.

    The records written after the checkpoint being resumed (they will be written again), a
    last line without its newline (a write cut by a kill), and the repeats two runs writing
    into one folder at once left (before ``raumvo train`` locked its folder). Rewritten
    atomically, so a kill here leaves the old file or the new one.
    """
    if not path.is_file():
        return
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    kept = {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise TrainingError(f"{path}: line {number} is not a JSON record ({exc.msg}); "
                                f"a kill only cuts the last line: repair or remove it") from None
        if record.get(key, -1) <= last:
            kept[record.get(key, -1)] = line  # one per step / epoch: the last written (two runs at once)
    kept = "".join(line for _, line in sorted(kept.items()))
    if kept != text:
        atomic_write_text(path, kept)


def _append_record(log, record: dict) -> None:
    """Write ``record`` as one JSON line and flush it (crash points: half of the line written, all of it)."""
    line = json.dumps(record) + "\n"

    def half_written():
        log.write(line[: len(line) // 2])
        log.flush()

    crash_point("log_line_half", before_kill=half_written)
    log.write(line)
    log.flush()
    crash_point("log_line_written")


def _fresh_meta() -> dict:
    """The loop's checkpointed bookkeeping at the start of a run (JSON; see checkpoint.py)."""
    return {"epoch": 0, "phase": 1, "phase_switch": {"best": None, "bad_epochs": 0, "switched_at": None},
            "best": {"simple_mono_vo": None, "raumvo": None}, "epoch_sums": {}, "epoch_steps": 0,
            "epoch_skipped": 0}


def _initial_state(config, workdir: pathlib.Path, resume: bool, loader, primary: bool):
    """``(state, meta)``: :func:`create_train_state` from ``seed``, or the ``latest`` checkpoint on resume.

    On the primary, everything written after that point by a run that was killed is removed
    first (it is written again): uncommitted checkpoint folders, best checkpoints of later
    steps, and the log records of later steps and epochs (all of them for a fresh start).
    """
    state = create_train_state(jax.random.key(config.seed), config.model, config.optim, config.data.image_size)
    meta = _fresh_meta()
    if resume:
        state, saved_meta = restore_checkpoint(workdir, "latest", state)
        meta = {**meta, **saved_meta}  # checkpoints from before "epoch_skipped": none skipped
        saved = meta["loader"]
        if jax.process_count() > 1:  # the primary's state: epoch and position are common, the seed is ours
            saved = {**saved, "sampler": {**saved["sampler"], "seed": loader.sampler.seed}}
        loader.load_state_dict(saved)
    if primary:
        discard_after(workdir, int(state.step))
        _truncate_log(workdir / "metrics_steps.jsonl", "step", int(state.step))
        _truncate_log(workdir / "metrics_epochs.jsonl", "epoch", int(meta["epoch"]) - 1)
    distributed.barrier("raumvo_truncate_logs")
    return state, meta


# ----------------------------------------------------------------------------- the epoch's steps
def train_epoch(state, step_fn, loader, mesh, meta: dict, steps_log, *, log_every: int, progress: bool = False,
                max_steps: int | None = None):
    """The rest of the running epoch: ``(state, meta, steps done here, finished)``.

    Continues from ``meta["epoch_steps"]`` (the loader holds the same position). The steps'
    metrics stay on the device, queued, and are fetched at every step that is a multiple of
    ``log_every``, at the epoch's end and at ``max_steps`` (so the host does not wait for each
    step: jax dispatches the next one meanwhile); then :func:`_account_steps` adds them in step
    order. ``max_steps`` ends the call after that many steps (``finished`` is then False unless
    the epoch ended too).
    """
    from tqdm import tqdm

    meta = {**meta, "epoch_sums": dict(meta["epoch_sums"])}
    step, num_skipped = (int(x) for x in distributed.host_value((state.step, state.num_skipped)))
    start, queued, done = meta["epoch_steps"], [], 0
    bar = tqdm(total=len(loader), initial=start, desc=f"epoch {meta['epoch']} phase {meta['phase']}",
               disable=not progress, dynamic_ncols=True)
    try:
        t_last = time.perf_counter()
        for batch in loader.epoch():
            state, metrics = step_fn(state, shard_batch(batch, mesh))
            queued.append(metrics)
            done += 1
            crash_point("step_done")
            stop = max_steps is not None and done >= max_steps
            if (step + done) % log_every == 0 or stop or start + done >= len(loader):
                fetched = distributed.host_value(queued)
                now = time.perf_counter()
                step_s, t_last, queued = (now - t_last) / len(fetched), now, []
                num_skipped = _account_steps(meta, fetched, step + done - len(fetched), num_skipped, step_s,
                                             steps_log, log_every)
                bar.set_postfix(loss=f"{float(fetched[-1]['loss']):.4f}", s_step=f"{step_s:.2f}")
                bar.update(len(fetched))
            if stop:
                break
    finally:
        bar.close()
    return state, meta, done, meta["epoch_steps"] >= len(loader)


def _account_steps(meta: dict, fetched: list, first: int, num_skipped: int, step_s: float, steps_log,
                   log_every: int) -> int:
    """Book the fetched metrics of steps ``first + 1 ...`` into ``meta``; returns the skipped count so far.

    Each finite step's metrics (and ``step_s``, the queue's mean wall time per step) are added to
    ``meta["epoch_sums"]``; a skipped (non-finite) step is counted in ``meta["epoch_skipped"]``
    and said on stdout; every ``log_every``-th step and every skipped one is logged to ``steps_log``.
    """
    epoch, phase, sums = meta["epoch"], meta["phase"], meta["epoch_sums"]
    for offset, metrics in enumerate(fetched, 1):
        step = first + offset
        scalars = {k: float(v) for k, v in metrics.items()}
        scalars["step_s"] = step_s
        meta["epoch_steps"] += 1
        if scalars["skipped"]:
            meta["epoch_skipped"] += 1
            num_skipped += 1
            print(f"step {step}: non-finite loss or gradient, update skipped ({num_skipped} so far)", flush=True)
        else:
            for k, v in scalars.items():
                sums[k] = sums.get(k, 0.0) + v
        if step % log_every == 0 or scalars["skipped"]:
            _append_record(steps_log, {"step": step, "epoch": epoch, "phase": phase, **scalars})
    return num_skipped


def _epoch_means(meta: dict, epoch: int, max_skipped_fraction: float) -> dict:
    """Mean of each metric over the epoch's finite steps; TrainingError when too many were skipped."""
    steps, skipped = meta["epoch_steps"], meta["epoch_skipped"]
    if steps and skipped / steps > max_skipped_fraction:
        raise TrainingError(f"epoch {epoch}: {skipped} of {steps} steps had a non-finite loss or gradient "
                            f"(more than train.max_skipped_fraction = {max_skipped_fraction}); the run stops "
                            f"(try a lower optim.learning_rate)")
    finite = max(steps - skipped, 1)
    return {k: v / finite for k, v in meta["epoch_sums"].items()}


# ----------------------------------------------------------------------------- per-epoch rules
def adjust_learning_rate(state, mean_loss: float, mesh):
    """``(state, halved)``: the learning rate times ``optim.plateau_factor`` after ``optim.plateau_patience``
    epochs without a lower mean loss (the rule and its state live in the optimizer:
    :meth:`raumvo_jax.train.plateau.PlateauAdam.end_epoch`; only its scalars move)."""
    opt_state, halved = state.tx.end_epoch(state.opt_state, mean_loss, put=lambda x: replicate(x, mesh))
    return state.replace(opt_state=opt_state), halved


def evaluate_epoch(config, state, phase: int, evaluate: Callable | None):
    """``(evaluation dict or {}, score or None)`` of the epoch's networks.

    With ``evaluate`` (on the primary process; the score is broadcast): its dict and the
    score t_err (ATE where t_err is undefined, as on sequences shorter than 100 m). Without
    it: no evaluation and no score (:func:`save_best` then uses the mean training loss).
    """
    if evaluate is None:
        return {}, None
    evaluation, score = {}, None
    if distributed.is_primary():  # the other processes take the primary's verdict (one evaluation)
        from raumvo_jax.train.model import model_from_state

        host = distributed.host_value(state)
        evaluation = evaluate(model_from_state(config, host.params, host.batch_stats), phase)
        score = evaluation["t_err"] if evaluation["t_err"] is not None else evaluation["ate"]
    return evaluation, distributed.broadcast_from_primary(score)


def save_best(workdir, state, meta: dict, loader, phase: int, score, evaluation: dict) -> bool:
    """Save the phase's best checkpoint (``simple_mono_vo`` / ``raumvo``) when ``score`` (lower is better) beats it."""
    kind = "simple_mono_vo" if phase == 1 else "raumvo"
    best = meta["best"][kind]
    if score is None or not math.isfinite(score) or (best is not None and score >= best):
        return False
    meta["best"][kind] = score
    save_checkpoint(workdir, kind, state, {**meta, "epoch": meta["epoch"] + 1, "metrics": evaluation,
                                           "loader": loader.state_dict()})
    crash_point("best_saved")
    return True


def switch_phase(state, meta: dict, mean_photometric: float, train_config, mesh):
    """``(state, meta, switched)`` after a phase-1 epoch: phase 2 at ``train.phase2_epoch`` ("epoch" mode)
    or after ``phase2_patience`` epochs without a lower photometric loss, not before
    ``phase2_min_epochs`` ("plateau" mode). The learning-rate plateau restarts (the loss gains terms)."""
    epoch = meta["epoch"]
    if train_config.phase2_mode == "epoch":
        go = epoch + 1 >= train_config.phase2_epoch
    else:
        meta = {**meta, "phase_switch": plateau_update(meta["phase_switch"], mean_photometric)}
        go = (meta["phase_switch"]["bad_epochs"] >= train_config.phase2_patience
              and epoch + 1 >= train_config.phase2_min_epochs)
    if go:
        meta = {**meta, "phase": 2, "phase_switch": {**meta["phase_switch"], "switched_at": epoch + 1}}
        state = state.replace(opt_state=state.tx.restart(state.opt_state, put=lambda x: replicate(x, mesh)))
    return state, meta, go


def _judge_epoch(config, workdir, state, meta: dict, loader, means: dict, evaluate: Callable | None) -> dict:
    """The epoch record's ``eval_network`` / ``eval`` / ``best`` entries: evaluate (every ``eval.every``
    epochs and after the last) and save the phase's best checkpoint (:func:`save_best`)."""
    epoch, phase = meta["epoch"], meta["phase"]
    if evaluate is None:
        evaluation, score = {}, means["loss"]
    elif (epoch + 1) % config.eval.every == 0 or epoch + 1 == config.train.max_epochs:
        evaluation, score = evaluate_epoch(config, state, phase, evaluate)
    else:
        return {}
    entries = {}
    if "network" in evaluation:
        entries["eval_network"] = evaluation.pop("network")
    if evaluation:
        entries["eval"] = evaluation
    if save_best(workdir, state, meta, loader, phase, score, evaluation):
        entries["best"] = "simple_mono_vo" if phase == 1 else "raumvo"
    return entries


def _end_epoch(config, workdir, state, meta: dict, loader, mesh, evaluate, epochs_log, progress: bool):
    """``(state, meta)`` after a finished epoch: its record, the learning-rate rule, the evaluation and
    best checkpoint, the phase switch, then ``latest`` (the next epoch's start)."""
    epoch, phase = meta["epoch"], meta["phase"]
    means = _epoch_means(meta, epoch, config.train.max_skipped_fraction)
    record = {"epoch": epoch, "phase": phase, "step": int(distributed.host_value(state.step)),
              "learning_rate": learning_rate(state), **{f"train_{k}": v for k, v in means.items()},
              "skipped_steps": meta["epoch_skipped"]}
    state, halved = adjust_learning_rate(state, means["loss"], mesh)
    if halved:
        record["learning_rate_halved"] = True
    record.update(_judge_epoch(config, workdir, state, meta, loader, means, evaluate))
    if phase == 1:
        state, meta, switched = switch_phase(state, meta, means["photometric"], config.train, mesh)
        if switched:
            record["phase_switch"] = True
            crash_point("phase_switch")
    _append_record(epochs_log, record)
    crash_point("epoch_record_written")
    if progress:
        ev = record.get("eval", {})
        print(f"epoch {epoch} phase {phase}: loss {means['loss']:.4f} photometric {means['photometric']:.4f} "
              f"t_err {ev.get('t_err')} r_err {ev.get('r_err')} lr {record['learning_rate']:.2e}", flush=True)
    meta = {**meta, "epoch": epoch + 1, "epoch_sums": {}, "epoch_steps": 0, "epoch_skipped": 0}
    save_checkpoint(workdir, "latest", state, {**meta, "loader": loader.state_dict()})
    return state, meta


# ----------------------------------------------------------------------------- the driver
def _open_workdir(workdir: pathlib.Path, config, overwrite: bool, primary: bool) -> bool:
    """:func:`_prepare_workdir` on the primary (one writer of config.json and the logs), the others
    waiting for it; True when there is a ``latest`` checkpoint to resume from."""
    if primary:
        resume = _prepare_workdir(workdir, config, overwrite)
    distributed.barrier("raumvo_prepare_workdir")
    return resume if primary else latest_step(workdir, "latest") is not None


def _make_loader(config, sequences, caches):
    """This process's :class:`raumvo_jax.data.TripletLoader` of the training sequences (``data``, ``train``)."""
    from raumvo_jax.data import TripletLoader

    return TripletLoader(sequences, batch_size=distributed.process_batch_size(config.train.batch_size),
                         image_size=tuple(config.data.image_size),
                         samples_per_epoch=distributed.process_batch_size(config.train.samples_per_epoch),
                         seed=distributed.process_seed(config.seed), augment=config.data.augment,
                         flip=config.data.flip, matches=caches, max_matches=config.data.max_matches,
                         confidence_threshold=config.data.match_threshold, num_workers=config.train.num_workers)


def train(config, data_root, workdir, *, evaluate: Callable | None = None, data=None, overwrite: bool = False,
          stop_after_steps: int | None = None, progress: bool = True, devices=None) -> dict:
    """Train (or resume) a run; returns a summary dict (epochs, steps, best scores, skipped updates, the
    convolutions used: ``conv_backend``, "xla" or "onednn", also printed at the start).

    config: a config of :mod:`raumvo_jax.configs` (validated again here, so a config built or
    edited in a script is checked before anything is written). evaluate: ``evaluate(model,
    phase) -> dict`` with ``t_err``, ``r_err``, ``ate``, ``f2f_success``, ``sequences`` (and
    ``network`` in phase 2), called every ``eval.every`` epochs; each phase's best checkpoint
    is then the one of the lowest t_err (ATE where t_err is None). Without it there is no
    per-epoch evaluation and each phase's best checkpoint is its epoch of the lowest mean
    training loss. data: :func:`open_training_data`'s result, when the caller opened it
    already. ``stop_after_steps`` ends this call after that many steps of this call (after
    saving ``latest``), as a run killed right after a checkpoint: for resume tests.
    """
    config = configs.validate(config, "config")
    workdir = pathlib.Path(workdir)
    if data is None:
        data = open_training_data(config.data, config.eval, data_root, need_matches=config.loss.rotation != 0.0)
    mesh = make_mesh(devices)
    if config.train.batch_size % mesh.devices.size:
        raise TrainingError(f"config train.batch_size {config.train.batch_size} does not divide over "
                            f"{mesh.devices.size} devices")
    check_matched_pairs(data[1], config)
    loader, logs = _make_loader(config, data[0], data[1]), []
    primary = distributed.is_primary()
    resume = _open_workdir(workdir, config, overwrite, primary)
    progress = progress and primary
    backend, why = choose_conv_backend(config.model)  # builds oneDNN's custom calls on first use
    if primary:
        print(f"convolutions: {backend} ({why})", flush=True)
    try:
        state, meta = _initial_state(config, workdir, resume, loader, primary)
        state = replicate(state, mesh)
        logs = [open(workdir / name if primary else os.devnull, "a")
                for name in ("metrics_steps.jsonl", "metrics_epochs.jsonl")]
        budget = stop_after_steps
        while meta["epoch"] < config.train.max_epochs:
            step_fn = make_train_step(config.model, config.loss, config.f2f, meta["phase"])
            state, meta, done, finished = train_epoch(state, step_fn, loader, mesh, meta, logs[0],
                                                      log_every=config.train.log_every, progress=progress,
                                                      max_steps=budget)
            if not finished:  # stopped mid-epoch (stop_after_steps)
                save_checkpoint(workdir, "latest", state, {**meta, "loader": loader.state_dict()})
                break
            state, meta = _end_epoch(config, workdir, state, meta, loader, mesh, evaluate, logs[1], progress)
            budget = None if budget is None else budget - done
            if budget is not None and budget <= 0:
                break
    finally:
        for log in logs:
            log.close()
        loader.close()
    return {"epoch": meta["epoch"], "step": int(distributed.host_value(state.step)), "phase": meta["phase"],
            "best": meta["best"], "num_skipped": int(distributed.host_value(state.num_skipped)),
            "workdir": os.fspath(workdir), "conv_backend": backend}


# ----------------------------------------------------------------------------- plots
def plot_run(workdir, out_dir=None) -> list[str]:
    """PNG curves of a run (loss terms per step, t_err / r_err per epoch); returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    workdir = pathlib.Path(workdir)
    out_dir = pathlib.Path(out_dir or workdir)
    steps = [json.loads(x) for x in open(workdir / "metrics_steps.jsonl") if x.strip()]
    epochs = [json.loads(x) for x in open(workdir / "metrics_epochs.jsonl") if x.strip()]
    paths = []
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, key in zip(axes, ("photometric", "smoothness", "loss")):
        ax.plot([s["step"] for s in steps], [s[key] for s in steps], lw=0.5, alpha=0.5, label="step")
        ax.plot([e["step"] for e in epochs], [e[f"train_{key}"] for e in epochs], "o-", label="epoch mean")
        ax.set_title(key)
        ax.set_xlabel("step")
        ax.legend()
    switch = [e["step"] for e in epochs if e.get("phase_switch")]
    for ax in axes:
        for s in switch:
            ax.axvline(s, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    paths.append(os.fspath(out_dir / "losses.png"))
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in zip(axes, ("t_err", "r_err")):
        for label, field in (("pose net", "eval_network"), ("as selected (F2F in phase 2)", "eval")):
            xs = [e["epoch"] for e in epochs if e.get(field) and e[field].get(key) is not None]
            ys = [e[field][key] for e in epochs if e.get(field) and e[field].get(key) is not None]
            if field == "eval_network":  # phase 1 records hold the network alone in "eval"
                xs = [e["epoch"] for e in epochs if e.get("eval") and e.get("phase") == 1] + xs
                ys = [e["eval"][key] for e in epochs if e.get("eval") and e.get("phase") == 1] + ys
            if xs:
                ax.plot(xs, ys, "o-", label=label)
        ax.set_title(f"{key} on the training sequences")
        ax.set_xlabel("epoch")
        ax.legend()
    fig.tight_layout()
    paths.append(os.fspath(out_dir / "odometry.png"))
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths
