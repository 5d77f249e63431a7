"""Run folders and orbax checkpoints (the trained-checkpoint format).

A run folder ``RUN/`` holds::

    config.json                 the resolved config (refuse to reuse RUN with another one)
    metrics_steps.jsonl         one JSON object per logged step
    metrics_epochs.jsonl        one JSON object per epoch (losses, lr, evaluation)
    checkpoints/latest/<step>/  the newest state (resume point)
    checkpoints/simple_mono_vo/<step>/  best phase-1 state by training-sequence t_err
    checkpoints/raumvo/<step>/  best phase-2 state by training-sequence t_err (F2F-corrected)

Each checkpoint is an orbax composite of ``state`` (a pytree: ``step``,
``params`` and ``batch_stats`` as ``{"depth": ..., "pose": ...}``,
``opt_state`` (Adam's and the learning-rate plateau's state), ``rng``,
``num_skipped``) and ``meta`` (JSON: ``epoch`` (the number of finished epochs),
``phase``, ``loader`` (sampler state), ``phase_switch``, ``best`` (best score per kind: t_err, or the mean training loss when the run has no
evaluation), ``metrics`` (the evaluation it was chosen by), ``epoch_sums`` /
``epoch_steps`` / ``epoch_skipped`` (the running epoch's sums over its finite
steps, its steps, its skipped steps)).

Crash safety. Orbax writes a step into ``<step>.orbax-checkpoint-tmp`` (its items into
``state.orbax-checkpoint-tmp`` / ``meta.orbax-checkpoint-tmp`` inside it) and renames it to
``<step>`` when everything is written, so a step folder without that suffix is complete; a
kill can leave the temporary folder behind, or, with ``max_to_keep=1``, two complete steps
(the new one renamed, the old one not yet deleted; the newest is the checkpoint). At the
start of a run :func:`discard_after` removes every temporary folder, every best checkpoint
newer than the step being resumed (one written by a run killed before it saved ``latest`` at
that step: the resumed run writes it again) and the older of two complete steps, so the next
save never meets a step that exists already; :func:`save_checkpoint` replaces one that does anyway.
"""

from __future__ import annotations

import os
import pathlib
import shutil

import jax
import orbax.checkpoint as ocp

from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.configs import read_json, to_json
from raumvo_jax.train.crash_points import crash_point
from raumvo_jax.train.distributed import host_value
from raumvo_jax.train.plateau import legacy_opt_state
from raumvo_jax.train.state import TrainState

__all__ = ["CHECKPOINT_KINDS", "CheckpointError", "state_to_tree", "tree_to_state", "save_checkpoint", "restore_checkpoint",
           "latest_step", "discard_after", "write_run_config", "read_run_config"]

CHECKPOINT_KINDS = ("latest", "simple_mono_vo", "raumvo")
_TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a step it has not committed (orbax.checkpoint.utils)


def state_to_tree(state: TrainState) -> dict:
    return {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
            "opt_state": state.opt_state, "rng": state.rng, "num_skipped": state.num_skipped}


def tree_to_state(tree: dict, template: TrainState) -> TrainState:
    return template.replace(**tree)


def _manager(run_dir, kind: str) -> ocp.CheckpointManager:
    if kind not in CHECKPOINT_KINDS:
        raise ValueError(f"checkpoint kind must be one of {CHECKPOINT_KINDS}, got {kind!r}")
    path = pathlib.Path(run_dir).absolute() / "checkpoints" / kind
    options = ocp.CheckpointManagerOptions(max_to_keep=1, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(path, options=options, item_names=("state", "meta"))


def save_checkpoint(run_dir, kind: str, state: TrainState, meta: dict) -> None:
    """Write ``state`` and ``meta`` as checkpoint ``kind`` at ``state.step`` (orbax writes atomically).

    A complete checkpoint of the same step (left by a run killed before it could go on) is
    replaced: the one written last is the one kept.
    """
    step = int(host_value(state.step))
    with _manager(run_dir, kind) as manager:
        if step in manager.all_steps():
            manager.delete(step)
        crash_point("checkpoint_started")
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state_to_tree(state)),
                                                   meta=ocp.args.JsonSave(meta)), force=True)
        manager.wait_until_finished()
    crash_point("checkpoint_committed")


def latest_step(run_dir, kind: str):
    """Step of the stored checkpoint ``kind``, or None."""
    path = pathlib.Path(run_dir) / "checkpoints" / kind
    if not path.is_dir():
        return None
    with _manager(run_dir, kind) as manager:
        return manager.latest_step()


def discard_after(run_dir, step: int) -> list[str]:
    """Remove what a killed run left that the run resuming at ``step`` does not use; returns the paths.

    In every kind's folder: the uncommitted orbax folders (``*.orbax-checkpoint-tmp*``); for
    the best checkpoints (``simple_mono_vo``, ``raumvo``) the steps after ``step`` (0 for a run
    starting afresh: the resumed run writes them again); then every step but the newest left
    (``max_to_keep=1``: a kill after orbax renamed a new step and before it deleted the old
    one leaves both). ``latest`` itself is never newer than the step resumed from it.
    """
    removed = []
    for kind in CHECKPOINT_KINDS:
        folder = pathlib.Path(run_dir) / "checkpoints" / kind
        if not folder.is_dir():
            continue
        stale = [e for e in folder.iterdir() if _TMP_SUFFIX in e.name]
        steps = sorted((int(e.name), e) for e in folder.iterdir() if e.name.isdigit())
        if kind != "latest":
            stale += [e for s, e in steps if s > step]
            steps = [(s, e) for s, e in steps if s <= step]
        stale += [e for _, e in steps[:-1]]
        for entry in sorted(stale):
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(os.fspath(entry))
    return removed


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored: one line naming its folder, its kind and what is wrong."""


def _dotted(path) -> str:
    """``params.depth.encoder.conv1.kernel`` of a ``jax.tree_util`` key path."""
    return ".".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _check_items(folder: pathlib.Path, kind: str) -> None:
    """Both items of a committed step are there, each with the file orbax reads first."""
    for item, first in (("state", "manifest.ocdbt"), ("meta", "metadata")):
        if not (folder / item).is_dir():
            raise CheckpointError(f"{folder}: damaged '{kind}' checkpoint: its '{item}' item is missing "
                                  f"(no folder {folder / item})")
        if not (folder / item / first).is_file():
            raise CheckpointError(f"{folder}: damaged '{kind}' checkpoint: its '{item}' item has no {first}")


def _check_shapes(abstract: dict, folder: pathlib.Path, kind: str) -> None:
    """The stored networks' arrays against the template's (the run's config.json): one line for
    the first array that is missing or of another shape, before orbax is asked to restore them."""
    from etils import epath

    try:
        stored = ocp.PyTreeCheckpointHandler().metadata(epath.Path(folder / "state"))
        stored = getattr(stored, "tree", stored)
        have = {_dotted(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(stored)[0]}
    except Exception:  # noqa: BLE001 (unreadable metadata: the restore names what is wrong)
        return
    for path, want in jax.tree_util.tree_flatten_with_path({k: abstract[k] for k in ("params", "batch_stats")})[0]:
        key = _dotted(path)
        shape = tuple(getattr(have.get(key), "shape", None) or ()) if key in have else None
        if shape is None or shape != tuple(want.shape):
            found = "has no such array" if shape is None else f"holds shape {shape}"
            raise CheckpointError(f"{folder}: '{kind}' checkpoint: {key} {found}, the run's config.json describes "
                                  f"{tuple(want.shape)}: another network (config model.*) than the one saved")


def _what_failed(message: str, folder: pathlib.Path) -> str:
    """What an orbax / tensorstore error of a restore says is wrong, in a few words: a path
    inside ``folder`` that does not exist, or the array whose data could not be read."""
    import re

    for path in re.findall(r"(/[^\s'\"\],]+)", message):
        if path.startswith(os.fspath(folder)) and not os.path.exists(path):
            return f"missing file {os.path.relpath(path, folder)}"
    array = re.search(r"'path': '([\w.]+)/'", message)
    if array:
        return (f"the data of {array.group(1)} cannot be read (a file of state/ocdbt.process_*/d/ "
                f"is missing or damaged)")
    lines = message.strip().splitlines()
    return lines[0][:300] if lines else "unreadable"


def restore_checkpoint(run_dir, kind: str, template: TrainState):
    """``(state, meta)`` of checkpoint ``kind``; ``template`` gives the tree structure, shapes and ``tx``.

    The template may be abstract (``jax.eval_shape`` of :func:`create_train_state`). A damaged
    checkpoint (an item or a data file missing, arrays of another network) is one
    :class:`CheckpointError` line naming the step's folder, the kind and what is wrong. A checkpoint
    saved before the learning-rate plateau lived in ``opt_state`` (its ``meta["plateau"]``) is
    restored into today's layout (:func:`raumvo_jax.train.plateau.legacy_opt_state`).
    """
    step = latest_step(run_dir, kind)
    if step is None:
        raise FileNotFoundError(f"{os.fspath(run_dir)}: no '{kind}' checkpoint in checkpoints/{kind}")
    folder = pathlib.Path(run_dir).absolute() / "checkpoints" / kind / str(step)
    _check_items(folder, kind)
    with _manager(run_dir, kind) as manager:
        try:
            meta = dict(manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
            legacy = "plateau" in meta  # Adam's state alone as opt_state
            target = template.replace(opt_state=template.opt_state.inner) if legacy else template
            abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, state_to_tree(target))
            _check_shapes(abstract, folder, kind)
            restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except CheckpointError:
            raise
        except Exception as exc:  # noqa: BLE001 (orbax and tensorstore errors: many lines, many types)
            if os.environ.get("RAUMVO_DEBUG"):
                raise
            raise CheckpointError(f"{folder}: damaged '{kind}' checkpoint: "
                                  f"{_what_failed(str(exc) or type(exc).__name__, folder)}") from None
    state = tree_to_state(restored["state"], target)
    if legacy:
        opt_state, meta = legacy_opt_state(state.opt_state, meta)
        state = state.replace(opt_state=opt_state)
    return state.replace(tx=template.tx), meta


def write_run_config(run_dir, config) -> None:
    """Save a run's config as ``RUN/config.json`` (canonical JSON, written atomically)."""
    atomic_write_text(pathlib.Path(run_dir) / "config.json", to_json(config) + "\n")


def read_run_config(run_dir):
    """The validated config (a locked ConfigDict) saved in ``RUN/config.json``."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{os.fspath(run_dir)}: no config.json (not a raumvo training run folder)")
    return read_json(path)
