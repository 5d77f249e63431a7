"""A training run killed (SIGKILL) at any instant and started again with the same command ends as if never stopped.

The property (issue 17): after any number of kills and restarts, the final parameters, batch
statistics, optimizer state, rng, step, loader position and loop bookkeeping of ``latest`` and of
both best checkpoints (``simple_mono_vo``, ``raumvo``), and both metrics logs, equal those of an
uninterrupted run - bitwise for arrays, records equal once the wall-clock fields (``step_s``) are
removed - with no duplicate record and no uncommitted orbax folder left.

The run: ``train()`` of the smoke config on a tiny synthetic world, 2 epochs of 2 steps, phase 2
from epoch 1, no per-epoch evaluation (each phase's best checkpoint is its epoch of the lowest
mean training loss: one of each phase), started by :data:`_RUNNER` in a subprocess. Every
subprocess shares the session's XLA compilation cache (tests/_jax_cache.py), so only the first
compiles. Kill points are deterministic: the runner installs a hook (tests/_crash_hook.py) at the
loop's named instants (raumvo_jax/train/crash_points.py) that kills at ``<event>:<n>``, its
first argument after the folders: the events of the loop and the checkpoint writer, and three
inside orbax's commit, which the runner adds by wrapping orbax's ``async_path.mkdir`` /
``rename`` (``orbax_tmp_created``: a ``*.orbax-checkpoint-tmp`` folder made; ``orbax_rename``:
just before an item or step folder is renamed onto its final name; ``orbax_renamed``: just after).

Each subprocess costs ~10-20 s on 2 cores (tracing the two phases' steps dominates), so the
default test kills a chain of attempts at a chosen subset (see :data:`_CHAIN`); setting
``RAUMVO_CRASH_EVERY_POINT=1`` also runs a kill at every event occurrence of the reference run
(``RAUMVO_CRASH_JOBS=N`` runs N at a time), which is how the subset was validated
(docs/notes/issue-17-crash.md). A last test kills at a random instant (seeded), for what the
named events miss.
"""

from __future__ import annotations

import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
import pytest

from raumvo_jax import configs
from raumvo_jax.train.checkpoint import CHECKPOINT_KINDS, latest_step, restore_checkpoint
from raumvo_jax.train.state import create_train_state
from test_train_loop import world  # noqa: F401  (the tiny synthetic world: one sequence of 8 frames, 64x32)

REPO = pathlib.Path(__file__).resolve().parents[1]
OVERRIDES = ["train.max_epochs=2", "train.samples_per_epoch=4", "train.phase2_epoch=1", "loss.rotation=0.0"]

_RUNNER = textwrap.dedent('''
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)  # as tests/conftest.py (the same programs as the other tests)
    jax.config.update("jax_numpy_rank_promotion", "raise")
    sys.path.insert(0, {tests!r})
    from _crash_hook import kill_hook
    from orbax.checkpoint._src.path import async_path
    from raumvo_jax.train.crash_points import crash_point, set_hook

    set_hook(kill_hook(sys.argv[3] or None, sys.argv[4] or None))  # kill point <event>:<n>, event trace file

    _rename, _mkdir = async_path.rename, async_path.mkdir

    async def rename(src, dst, *args, **kwargs):
        crash_point("orbax_rename")
        await _rename(src, dst, *args, **kwargs)
        crash_point("orbax_renamed")

    async def mkdir(path, *args, **kwargs):
        await _mkdir(path, *args, **kwargs)
        if ".orbax-checkpoint-tmp" in str(path):
            crash_point("orbax_tmp_created")

    async_path.rename, async_path.mkdir = rename, mkdir
    from raumvo_jax import configs
    from raumvo_jax.train.loop import train
    train(configs.load("smoke", {overrides!r}), sys.argv[1], sys.argv[2], progress=False)
''').format(overrides=OVERRIDES, tests=str(pathlib.Path(__file__).resolve().parent))

# The chain of the default test: each attempt is killed at its point (counted from that
# attempt's start), the next one restarts the same command; the last runs to the end.
# (n-th occurrence in a run of 2 epochs x 2 steps: checkpoint saves are best simple_mono_vo at
# step 2, latest 2, best raumvo 4, latest 4; each save renames its two items, then the step folder.)
_CHAIN = [
    "orbax_rename:6",   # fresh: the first `latest` written, its step folder not yet renamed (the issue's
                        # case); the best checkpoint of that step exists, so the fresh restart saves over it
    "log_line_half:3",  # fresh again: half of epoch 0's record in metrics_epochs.jsonl
    "best_saved:2",     # fresh: best raumvo saved at step 4, `latest` still at step 2 (phase 2 begun)
    "log_line_half:2",  # resumed at step 2: half of step 4's line in metrics_steps.jsonl
]


def _env() -> dict:
    return dict(os.environ, JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2")


def _command(world, workdir, at: str = "", trace: str = "") -> list[str]:
    return [sys.executable, "-c", _RUNNER, os.fspath(world), os.fspath(workdir), at, trace]


def _run(world, workdir, at: str = "", trace: str = "") -> subprocess.CompletedProcess:
    return subprocess.run(_command(world, workdir, at, trace), capture_output=True, text=True, cwd=REPO,
                          env=_env(), timeout=600)


def _finish(world, workdir, attempts: int = 3) -> None:
    """Run the command (no kill) until it ends normally."""
    for _ in range(attempts):
        result = _run(world, workdir)
        if result.returncode == 0:
            return
    raise AssertionError(f"the restarted run failed (exit {result.returncode}):\n{result.stderr[-3000:]}")


def _wall_clock_free(x):
    """``x`` without the wall-clock fields (``step_s``, ``train_step_s``), which no two runs share."""
    if isinstance(x, dict):
        return {k: _wall_clock_free(v) for k, v in x.items() if not k.endswith("step_s")}
    if isinstance(x, list):
        return [_wall_clock_free(v) for v in x]
    return x


def _outcome(workdir: pathlib.Path) -> dict:
    """Everything the property compares: each checkpoint's step, arrays and meta; both logs."""
    config = configs.load("smoke", OVERRIDES)
    template = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    out = {}
    for kind in CHECKPOINT_KINDS:
        folder = workdir / "checkpoints" / kind
        assert folder.is_dir(), kind
        leftovers = sorted(p.name for p in folder.iterdir() if not p.name.isdigit())
        assert leftovers == [], (kind, leftovers)  # no uncommitted orbax folder
        assert len(list(folder.iterdir())) == 1, (kind, sorted(p.name for p in folder.iterdir()))
        state, meta = restore_checkpoint(workdir, kind, template)
        leaves = jax.tree_util.tree_leaves_with_path((state.params, state.batch_stats, state.opt_state,
                                                      jax.random.key_data(state.rng), state.step, state.num_skipped))
        out[kind] = {"step": latest_step(workdir, kind), "meta": _wall_clock_free(meta),
                     "arrays": {jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}}
    for name, key in (("metrics_steps.jsonl", "step"), ("metrics_epochs.jsonl", "epoch")):
        text = (workdir / name).read_text()
        assert text.endswith("\n"), name
        records = [_wall_clock_free(json.loads(x)) for x in text.splitlines()]
        keys = [r[key] for r in records]
        assert len(set(keys)) == len(keys), (name, keys)  # no duplicate record
        out[name] = records
    return out


def _assert_same(got: dict, expected: dict, context: str) -> None:
    for kind in CHECKPOINT_KINDS:
        assert got[kind]["step"] == expected[kind]["step"], (context, kind)
        assert got[kind]["meta"] == expected[kind]["meta"], (context, kind)
        assert got[kind]["arrays"].keys() == expected[kind]["arrays"].keys(), (context, kind)
        for path, array in expected[kind]["arrays"].items():
            a = got[kind]["arrays"][path]
            assert a.dtype == array.dtype and a.shape == array.shape, (context, kind, path)
            assert a.tobytes() == array.tobytes(), (context, kind, path)  # bitwise
    for name in ("metrics_steps.jsonl", "metrics_epochs.jsonl"):
        assert got[name] == expected[name], (context, name)


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory):
    """The uninterrupted run: its outcome, its events in order (the kill points) and its wall time (s)."""
    workdir = tmp_path_factory.mktemp("reference")
    trace = workdir.parent / "reference_events.txt"
    start = time.perf_counter()
    result = _run(world, workdir, trace=os.fspath(trace))
    seconds = time.perf_counter() - start
    assert result.returncode == 0, result.stderr[-3000:]
    events = trace.read_text().split()
    outcome = _outcome(workdir)
    assert [r["step"] for r in outcome["metrics_steps.jsonl"]] == [1, 2, 3, 4]
    assert [r["epoch"] for r in outcome["metrics_epochs.jsonl"]] == [0, 1]
    assert [r.get("best") for r in outcome["metrics_epochs.jsonl"]] == ["simple_mono_vo", "raumvo"]
    assert {k: outcome[k]["step"] for k in CHECKPOINT_KINDS} == {"latest": 4, "simple_mono_vo": 2, "raumvo": 4}
    return outcome, events, seconds


def _killed_at(world, workdir, point: str) -> None:
    result = _run(world, workdir, at=point)
    assert result.returncode == -signal.SIGKILL, (point, result.returncode, result.stderr[-3000:])


@pytest.mark.slow
def test_killed_at_a_chain_of_points_the_run_ends_as_the_uninterrupted_one(world, reference, tmp_path):
    """Four kills in a row, then a run to the end: the outcome is the uninterrupted run's.

    The chain covers what broke before (issue 17): a kill while orbax writes the first
    ``latest`` (the restart starts afresh and meets a best checkpoint of the same step: it
    stopped with "Checkpoint for step 2 already exists", as this test did before the fix), a
    half-written line in each log, a kill between a best checkpoint's save and ``latest``'s,
    restarts from scratch and from a resumed checkpoint, in both phases. Every point is
    checked to be reached (each attempt must die by SIGKILL, not end or fail).
    """
    expected, events, _ = reference
    for point in _CHAIN:
        event, n = point.split(":")
        assert events.count(event) >= int(n), point  # the point exists in a whole run
        _killed_at(world, tmp_path, point)
    _finish(world, tmp_path)
    _assert_same(_outcome(tmp_path), expected, "chain")


def _one_kill(world, workdir, point: str, expected: dict) -> str | None:
    """Kill a fresh run at ``point``, restart it to the end, compare; the failure as text or None."""
    try:
        _killed_at(world, workdir, point)
        _finish(world, workdir)
        _assert_same(_outcome(workdir), expected, point)
    except AssertionError as exc:
        print(f"{point}: FAILED", flush=True)
        return f"{point}: {exc}"
    print(f"{point}: ok", flush=True)
    return None


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("RAUMVO_CRASH_EVERY_POINT") != "1",
                    reason="a kill at every event of a run: ~70 runs (set RAUMVO_CRASH_EVERY_POINT=1)")
def test_killed_at_every_event_the_run_ends_as_the_uninterrupted_one(world, reference, tmp_path):
    """For each event occurrence of the reference run (event ``e``, its ``n``-th time): a fresh run
    killed there, restarted to the end, ends as the uninterrupted one."""
    expected, events, _ = reference
    seen: dict[str, int] = {}
    occurrences = []
    for event in events:
        seen[event] = seen.get(event, 0) + 1
        occurrences.append((seen[event], event))
    # each event's first occurrence first, then the second ones, ...: a run cut short has covered every kind
    points = [f"{event}:{n}" for n, event in sorted(occurrences, key=lambda x: x[0])]
    jobs = int(os.environ.get("RAUMVO_CRASH_JOBS", "1"))
    with ThreadPoolExecutor(jobs) as pool:
        failures = [f for f in pool.map(lambda ip: _one_kill(world, tmp_path / str(ip[0]), ip[1], expected),
                                        enumerate(points)) if f]
    print(f"{len(points)} kill points, {len(failures)} failed")
    assert failures == [], "\n".join(failures)


@pytest.mark.slow
def test_killed_at_a_random_instant_the_run_ends_as_the_uninterrupted_one(world, reference, tmp_path):
    """A real ``kill -9`` after a random delay (seeded), then a run to the end: the same outcome.

    Catches instants the named events do not mark. The delay is drawn within the length of a
    run: the reference's at first (which includes its compilation, so it may be too long: a run
    that ends before its kill tells how long a run takes, and the draw is made again, in a new
    folder, within 30-95 % of that).
    """
    expected, _, seconds = reference
    rng = random.Random(17)
    for attempt in range(3):
        workdir = tmp_path / str(attempt)
        delay = rng.uniform(0.3, 0.95) * seconds
        start = time.perf_counter()
        child = subprocess.Popen(_command(world, workdir), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                 text=True, cwd=REPO, env=_env())
        try:
            child.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            child.send_signal(signal.SIGKILL)
        _, stderr = child.communicate(timeout=600)
        assert child.returncode in (0, -signal.SIGKILL), (attempt, delay, stderr[-3000:])
        if child.returncode == -signal.SIGKILL:
            break
        seconds = time.perf_counter() - start
    assert child.returncode == -signal.SIGKILL, "every run ended before its kill"
    _finish(world, workdir)
    _assert_same(_outcome(workdir), expected, f"random kill after {delay:.2f} s")


def test_discard_after_removes_uncommitted_folders_later_best_checkpoints_and_older_steps(tmp_path):
    from raumvo_jax.train.checkpoint import discard_after

    for name in ("latest/2", "latest/4.orbax-checkpoint-tmp", "simple_mono_vo/2", "raumvo/2", "raumvo/4",
                 "raumvo/6.orbax-checkpoint-tmp/state.orbax-checkpoint-tmp"):
        (tmp_path / "checkpoints" / name).mkdir(parents=True)

    def left():
        return sorted(p.relative_to(tmp_path / "checkpoints").as_posix() for p in (tmp_path / "checkpoints").glob("*/*"))

    removed = discard_after(tmp_path, 2)
    assert sorted(pathlib.Path(p).relative_to(tmp_path / "checkpoints").as_posix() for p in removed) == [
        "latest/4.orbax-checkpoint-tmp", "raumvo/4", "raumvo/6.orbax-checkpoint-tmp"]
    assert left() == ["latest/2", "raumvo/2", "simple_mono_vo/2"]
    # killed after orbax renamed step 4 and before it deleted step 2: the newest stays
    for name in ("latest/4", "raumvo/4"):
        (tmp_path / "checkpoints" / name).mkdir()
    assert discard_after(tmp_path, 4) == [os.fspath(tmp_path / "checkpoints" / k / "2") for k in ("latest", "raumvo")]
    assert left() == ["latest/4", "raumvo/4", "simple_mono_vo/2"]
    assert discard_after(tmp_path, 0) == [os.fspath(tmp_path / "checkpoints" / k / s) for k, s in
                                          (("simple_mono_vo", "2"), ("raumvo", "4"))]
    assert left() == ["latest/4"]


def test_a_step_saved_twice_keeps_the_last_save(tmp_path):
    """Orbax refuses a step that exists ("Checkpoint for step N already exists"); ours replaces it."""
    from raumvo_jax.train.checkpoint import save_checkpoint

    config = configs.load("smoke", OVERRIDES)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    save_checkpoint(tmp_path, "raumvo", state, {"saved": 1})
    save_checkpoint(tmp_path, "raumvo", state.replace(num_skipped=state.num_skipped + 3), {"saved": 2})
    restored, meta = restore_checkpoint(tmp_path, "raumvo", state)
    assert meta == {"saved": 2} and int(restored.num_skipped) == int(state.num_skipped) + 3
    assert [p.name for p in (tmp_path / "checkpoints" / "raumvo").iterdir()] == ["0"]


def test_truncated_log_keeps_earlier_records_and_drops_a_half_written_line(tmp_path):
    from raumvo_jax.train.loop import TrainingError, _truncate_log

    log = tmp_path / "metrics_steps.jsonl"
    log.write_text('{"step": 1}\n{"step": 2}\n{"step": 3}\n{"st')
    _truncate_log(log, "step", 2)
    assert log.read_text() == '{"step": 1}\n{"step": 2}\n'
    log.write_text('{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n')  # a damaged line inside: not ours to guess
    with pytest.raises(TrainingError, match=r"metrics_steps.jsonl: line 2 is not a JSON record"):
        _truncate_log(log, "step", 5)
    assert log.read_text() == '{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n'  # left as it was


def test_a_bad_kill_point_is_one_clear_error():
    from _crash_hook import parse_point

    assert parse_point("log_line_half:3") == ("log_line_half", 3)
    for bad in ("step_done", "step_done:0", ":2"):
        with pytest.raises(ValueError, match=rf"kill point '{bad}': expected <event>:<n>"):
            parse_point(bad)


def test_the_loop_reads_no_crash_setting_from_the_environment(monkeypatch):
    """The instants do nothing without a hook, whatever the environment says (the old variables included)."""
    from raumvo_jax.train import crash_points

    monkeypatch.setenv("RAUMVO_CRASH_AT", "step_done:1")
    crash_points.crash_point("step_done")  # returns: no hook, no kill
    seen = []
    previous = crash_points.set_hook(lambda event, before_kill: seen.append(event))
    try:
        crash_points.crash_point("step_done")
    finally:
        crash_points.set_hook(previous)
    assert seen == ["step_done"] and previous is None
