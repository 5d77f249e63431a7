"""The two-phase training loop: ``train(config, data_root, workdir) -> summary dict``.

Per epoch (``train.samples_per_epoch`` triplets drawn with replacement):
the jitted step of the current phase over the loader's batches (data-parallel
over the local devices), the epoch means of every metric, the learning-rate
plateau rule (halve after ``optim.plateau_patience`` epochs without a lower
mean loss), the phase switch (``train.phase2_mode``: at ``phase2_epoch``, or
on a plateau of the photometric loss), odometry of the pose network on the
training sequences (``eval``), and checkpoints (``latest`` always; the best
t_err of each phase as ``simple_mono_vo`` / ``raumvo``; phase-2 odometry uses
F2F rotations, as RAUM-VO at inference, when matches and F2F are available).

Resume: ``RUN/checkpoints/latest`` holds the state, the loader position, the
plateau and phase-switch states and the partial sums of the running epoch,
so a run stopped after any checkpoint and started again with the same
config ends with the same parameters as a run never stopped.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time

import jax
import numpy as np

from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.train.checkpoint import (latest_step, restore_checkpoint, save_checkpoint, write_json_atomic)
from raumvo_jax.train import distributed
from raumvo_jax.train.config import config_to_json, flatten
from raumvo_jax.train.state import create_train_state, learning_rate, set_learning_rate
from raumvo_jax.train.step import make_mesh, make_train_step, replicate, shard_batch

__all__ = ["train", "TrainingError", "open_training_data", "evaluate_odometry", "plot_run"]


class TrainingError(ValueError):
    """Bad input found before training starts (one line)."""


# ----------------------------------------------------------------------------- data
def open_training_data(config: dict, data_root, *, need_matches: bool):
    """``(train sequences, match caches or None, eval sequences)`` of a data root, checked up front."""
    from raumvo_jax.data import DataError, open_kitti_sequence, split_names

    root = os.fspath(data_root)
    if not os.path.isdir(root):
        raise TrainingError(f"data root not found: {root}")
    data_cfg = config["data"]
    try:
        names = data_cfg["train_sequences"] or split_names(root, "train")
    except DataError as exc:
        raise TrainingError(f"{root}: no training sequences ({exc})") from None
    stride = int(data_cfg.get("stride", 1))
    try:
        sequences = [open_kitti_sequence(root, n, stride=stride) for n in names]
    except (DataError, FileNotFoundError) as exc:
        raise TrainingError(str(exc)) from None
    caches = None
    folder = data_cfg.get("matches") or os.path.join(root, "matches")
    if need_matches or os.path.isdir(folder):
        from raumvo_jax.features.cache import load_match_cache

        caches = []
        for seq in sequences:
            path = os.path.join(folder, f"{seq.name}.npz")
            if not os.path.isfile(path):
                if need_matches:
                    raise TrainingError(f"{path}: no match cache for sequence {seq.name} (the rotation loss needs "
                                        f"it; build it with 'raumvo match --data {root} --seqs {seq.name}')")
                caches = None
                break
            caches.append(load_match_cache(path))
    eval_names = config["eval"].get("sequences") or names
    eval_sequences = [s for s in sequences if s.name in eval_names]
    try:
        eval_sequences += [open_kitti_sequence(root, n, stride=stride) for n in eval_names
                           if n not in {s.name for s in sequences}]
    except (DataError, FileNotFoundError) as exc:
        raise TrainingError(f"config eval.sequences {list(eval_names)}: {exc}") from None
    return sequences, caches, eval_sequences


# ----------------------------------------------------------------------------- evaluation
class _EvalFrames:
    """Resized uint8 frames of the evaluation sequences, read once."""

    def __init__(self, sequences, image_size, max_frames):
        from raumvo_jax.data import resize_image

        self.sequences = sequences
        self.frames = {}
        for seq in sequences:
            n = seq.num_frames if max_frames is None else min(seq.num_frames, int(max_frames))
            self.frames[seq.name] = np.stack([resize_image(seq.image(i), image_size) for i in range(n)])


def evaluate_odometry(model, eval_frames: _EvalFrames, config: dict, caches=None, use_f2f: bool = False) -> dict:
    """Odometry of each evaluation sequence with the run's settings; KITTI metrics (7-DoF) against ground truth.

    One path with ``raumvo odometry``: :func:`raumvo_jax.odometry.run_odometry` in mode
    ``pose_net`` (the pose network chained), or, with ``use_f2f`` for a sequence that has a match
    cache in ``caches`` (``{sequence name: MatchCache}``), mode ``raumvo`` (F2F's rotation where it
    is valid), with ``OdometrySettings.from_training_config(config)``.
    Returns ``{"sequences": {name: metrics}, "t_err": mean, "r_err": mean, "ate": mean,
    "f2f_success": fraction of pairs whose rotation is F2F's (None without F2F)}``; with
    ``use_f2f`` also ``"network"``: the same for the pose network's own rotations, from the same
    network pass.
    """
    from raumvo_jax import odometry
    from raumvo_jax.eval import average_metrics, evaluate_sequence
    from raumvo_jax.geometry import camera, se3

    size = tuple(int(v) for v in model.image_size)
    per_sequence, network, from_f2f = {}, {}, []

    def scores(seq, T_w_cam, n):
        metrics = evaluate_sequence(seq.poses, T_w_cam, align="7dof", frames=np.arange(n))
        return {k: (None if v is None else float(v)) for k, v in metrics.items()
                if isinstance(v, (int, float, np.floating, np.integer)) or v is None}

    for seq in eval_frames.sequences:
        if seq.poses is None:
            continue
        frames = eval_frames.frames[seq.name]
        n = len(frames)
        cache = caches.get(seq.name) if (use_f2f and caches is not None) else None
        settings = odometry.OdometrySettings.from_training_config(config, mode="pose_net" if cache is None else "raumvo")
        K = np.asarray(camera.resize_intrinsics(np.asarray(seq.K, np.float64), tuple(seq.image_size), size))
        frame_ids = np.asarray(seq.frame_ids)
        result = odometry.run_odometry(
            seq.name, n, lambda i, frames=frames: frames[i].astype(np.float32) / np.float32(255.0),
            model.predict_pose, settings, K=K,
            pair_matches=None if cache is None else (lambda p, cache=cache, ids=frame_ids: cache.pair(int(ids[p]))),
            match_size=None if cache is None else tuple(int(v) for v in cache.image_size))
        per_sequence[seq.name] = scores(seq, result.T_w_cam, n)
        if use_f2f:
            network[seq.name] = scores(seq, odometry.chain(se3.from_pose_vector(result.pose_vectors)), n)
            from_f2f.append(result.diagnostics.rotation_source == "f2f")

    def summary(by_sequence):  # the paper's plain means (None where a sequence has none)
        means = average_metrics(by_sequence, list(by_sequence)) or dict.fromkeys(("t_err", "r_err", "ate"))
        return {**means, "sequences": by_sequence}

    out = {**summary(per_sequence), "f2f_success": float(np.mean(np.concatenate(from_f2f))) if from_f2f else None}
    if use_f2f:
        out["network"] = {**summary(network), "f2f_success": None}
    return out


# ----------------------------------------------------------------------------- run folder
def _prepare_workdir(workdir: pathlib.Path, config: dict, overwrite: bool) -> bool:
    """Create or check the run folder; True when a checkpoint to resume from exists."""
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / "config.json"
    text = config_to_json(config)
    if path.is_file():
        with open(path) as f:
            saved = json.load(f)
        if config_to_json(saved) != text:
            if not overwrite:
                a, b = flatten(saved), flatten(config)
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
    write_json_atomic(path, config)
    return latest_step(workdir, "latest") is not None


def _truncate_log(path: pathlib.Path, key: str, last: int) -> None:
    """Drop records written after the checkpoint being resumed (they will be redone)."""
    if not path.is_file():
        return
    with open(path) as f:
        lines = [ln for ln in f if ln.strip() and json.loads(ln).get(key, -1) <= last]
    atomic_write_text(path, "".join(lines))


def _scalars(metrics) -> dict:
    return {k: float(v) for k, v in distributed.host_value(metrics).items()}


# ----------------------------------------------------------------------------- the loop
def train(config: dict, data_root, workdir, *, overwrite: bool = False, stop_after_steps: int | None = None,
          progress: bool = True, devices=None) -> dict:
    """Train (or resume) a run; returns a summary dict (epochs, steps, best t_err, skipped updates).

    ``stop_after_steps`` ends this call after that many steps of this call (after saving
    ``latest``), as a run killed right after a checkpoint: for resume tests.
    """
    from raumvo_jax.data import TripletLoader
    from raumvo_jax.train.model import model_from_state

    workdir = pathlib.Path(workdir)
    train_cfg, optim_cfg = config["train"], config["optim"]
    need_matches = float(config["loss"]["rotation"]) != 0.0
    sequences, caches, eval_sequences = open_training_data(config, data_root, need_matches=need_matches)
    if train_cfg["phase2_mode"] not in ("epoch", "plateau"):
        raise TrainingError(f"config train.phase2_mode must be 'epoch' or 'plateau', got {train_cfg['phase2_mode']!r}")
    mesh = make_mesh(devices)
    if int(train_cfg["batch_size"]) % mesh.devices.size:
        raise TrainingError(f"config train.batch_size {train_cfg['batch_size']} does not divide over "
                            f"{mesh.devices.size} devices")
    primary = distributed.is_primary()
    if primary:  # one writer of config.json and the logs; the other processes wait for it
        resume = _prepare_workdir(workdir, config, overwrite)
    distributed.barrier("raumvo_prepare_workdir")
    if not primary:
        resume = latest_step(workdir, "latest") is not None
    progress = progress and primary

    loader = TripletLoader(sequences, batch_size=distributed.process_batch_size(int(train_cfg["batch_size"])),
                           image_size=tuple(config["data"]["image_size"]),
                           samples_per_epoch=distributed.process_batch_size(int(train_cfg["samples_per_epoch"])),
                           seed=distributed.process_seed(int(config["seed"])),
                           augment=bool(config["data"]["augment"]), flip=bool(config["data"]["flip"]),
                           matches=caches, max_matches=int(config["data"]["max_matches"]),
                           confidence_threshold=float(config["data"]["match_threshold"]),
                           num_workers=int(train_cfg.get("num_workers", 2)))
    state = create_train_state(jax.random.key(int(config["seed"])), config)
    meta = {"epoch": 0, "phase": 1, "plateau": {"best": None, "bad_epochs": 0},
            "phase_switch": {"best": None, "bad_epochs": 0, "switched_at": None},
            "best": {"simple_mono_vo": None, "raumvo": None}, "epoch_sums": {}, "epoch_steps": 0}
    if resume:
        state, meta = restore_checkpoint(workdir, "latest", state)
        saved = meta["loader"]
        if jax.process_count() > 1:  # the primary's state: epoch and position are common, the seed is ours
            saved = {**saved, "sampler": {**saved["sampler"], "seed": loader.sampler.seed}}
        loader.load_state_dict(saved)
        if primary:
            _truncate_log(workdir / "metrics_steps.jsonl", "step", int(state.step))
            _truncate_log(workdir / "metrics_epochs.jsonl", "epoch", int(meta["epoch"]) - 1)
        distributed.barrier("raumvo_truncate_logs")
    state = replicate(state, mesh)
    steps = {}
    eval_frames = _EvalFrames(eval_sequences, tuple(config["data"]["image_size"]), config["eval"]["max_frames"])
    steps_log = open(workdir / "metrics_steps.jsonl" if primary else os.devnull, "a")
    epochs_log = open(workdir / "metrics_epochs.jsonl" if primary else os.devnull, "a")
    done_here = 0
    stopped = False
    bar = None
    try:
        from tqdm import tqdm

        while meta["epoch"] < int(train_cfg["max_epochs"]) and not stopped:
            epoch, phase = int(meta["epoch"]), int(meta["phase"])
            if phase not in steps:
                steps[phase] = make_train_step(config, phase)
            step_fn = steps[phase]
            bar = tqdm(total=len(loader), initial=int(meta["epoch_steps"]), desc=f"epoch {epoch} phase {phase}",
                       disable=not progress, dynamic_ncols=True)
            sums = dict(meta["epoch_sums"])
            t_last = time.perf_counter()
            for batch in loader.epoch():
                state, metrics = step_fn(state, shard_batch(batch, mesh))
                scalars = _scalars(metrics)
                now = time.perf_counter()
                scalars["step_s"] = now - t_last
                t_last = now
                for k, v in scalars.items():
                    sums[k] = sums.get(k, 0.0) + v
                meta["epoch_steps"] = int(meta["epoch_steps"]) + 1
                step = int(distributed.host_value(state.step))
                if scalars["skipped"]:
                    print(f"step {step}: non-finite loss or gradient, update skipped "
                          f"({int(distributed.host_value(state.num_skipped))} so far)", flush=True)
                if step % int(train_cfg["log_every"]) == 0 or scalars["skipped"]:
                    steps_log.write(json.dumps({"step": step, "epoch": epoch, "phase": phase, **scalars}) + "\n")
                    steps_log.flush()
                bar.set_postfix(loss=f"{scalars['loss']:.4f}", s_step=f"{scalars['step_s']:.2f}")
                bar.update(1)
                done_here += 1
                if stop_after_steps is not None and done_here >= stop_after_steps:
                    stopped = True
                    break
            bar.close()
            meta["epoch_sums"] = sums
            if stopped and int(meta["epoch_steps"]) < len(loader):
                meta["loader"] = loader.state_dict()
                save_checkpoint(workdir, "latest", state, meta)
                break
            # ---- end of epoch
            n = max(int(meta["epoch_steps"]), 1)
            means = {k: v / n for k, v in sums.items()}
            record = {"epoch": epoch, "phase": phase, "step": int(distributed.host_value(state.step)),
                      "learning_rate": learning_rate(state), **{f"train_{k}": v for k, v in means.items()}}
            # learning-rate plateau on the epoch's mean total loss
            plateau = meta["plateau"]
            if plateau["best"] is None or means["loss"] < plateau["best"]:
                plateau.update(best=means["loss"], bad_epochs=0)
            else:
                plateau["bad_epochs"] += 1
                if plateau["bad_epochs"] >= int(optim_cfg["plateau_patience"]):
                    state = set_learning_rate(state, learning_rate(state) * float(optim_cfg["plateau_factor"]))
                    state = replicate(state, mesh)  # the new learning rate onto every device
                    plateau["bad_epochs"] = 0
                    record["learning_rate_halved"] = True
            # odometry on the training sequences
            if (epoch + 1) % int(config["eval"]["every"]) == 0 or epoch + 1 == int(train_cfg["max_epochs"]):
                evaluation, t_err = {}, None
                if primary:  # the other processes take the primary's verdict (one evaluation)
                    host = distributed.host_value(state)
                    model = model_from_state(config, host.params, host.batch_stats)
                    use_f2f = phase == 2 and caches is not None
                    by_name = None if caches is None else {s.name: c for s, c in zip(sequences, caches)}
                    evaluation = evaluate_odometry(model, eval_frames, config, by_name, use_f2f=use_f2f)
                    if use_f2f:
                        record["eval_network"] = evaluation.pop("network")
                    record["eval"] = evaluation
                    t_err = evaluation["t_err"] if evaluation["t_err"] is not None else evaluation["ate"]
                t_err = distributed.broadcast_from_primary(t_err)
                kind = "simple_mono_vo" if phase == 1 else "raumvo"
                best = meta["best"][kind]
                if t_err is not None and math.isfinite(t_err) and (best is None or t_err < best):
                    meta["best"][kind] = t_err
                    record["best"] = kind
                    save_checkpoint(workdir, kind, state, {**meta, "epoch": epoch + 1, "metrics": evaluation,
                                                           "loader": loader.state_dict()})
            # phase switch
            switch = meta["phase_switch"]
            if phase == 1:
                if train_cfg["phase2_mode"] == "epoch":
                    go = epoch + 1 >= int(train_cfg["phase2_epoch"])
                else:
                    if switch["best"] is None or means["photometric"] < switch["best"]:
                        switch.update(best=means["photometric"], bad_epochs=0)
                    else:
                        switch["bad_epochs"] += 1
                    go = (switch["bad_epochs"] >= int(train_cfg["phase2_patience"])
                          and epoch + 1 >= int(train_cfg["phase2_min_epochs"]))
                if go:
                    meta["phase"] = 2
                    switch["switched_at"] = epoch + 1
                    meta["plateau"] = {"best": None, "bad_epochs": 0}  # the loss gains terms
                    record["phase_switch"] = True
            epochs_log.write(json.dumps(record) + "\n")
            epochs_log.flush()
            if progress:
                ev = record.get("eval", {})
                print(f"epoch {epoch} phase {phase}: loss {means['loss']:.4f} photometric {means['photometric']:.4f} "
                      f"t_err {ev.get('t_err')} r_err {ev.get('r_err')} lr {record['learning_rate']:.2e}", flush=True)
            meta.update(epoch=epoch + 1, epoch_sums={}, epoch_steps=0)
            meta["loader"] = loader.state_dict()
            save_checkpoint(workdir, "latest", state, meta)
    finally:
        if bar is not None:
            bar.close()
        steps_log.close()
        epochs_log.close()
        loader.close()
    return {"epoch": int(meta["epoch"]), "step": int(distributed.host_value(state.step)), "phase": int(meta["phase"]),
            "best": meta["best"], "num_skipped": int(distributed.host_value(state.num_skipped)), "workdir": os.fspath(workdir)}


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
