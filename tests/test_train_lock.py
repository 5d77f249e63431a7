"""One run per run folder (raumvo_jax/train/_lock.py) and logs with one record per step.

"Another run" is a real second process holding the lock (killed with SIGKILL for the stale case),
as the user meets it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from raumvo_jax.train import _lock
from raumvo_jax.train._lock import LOCK_NAME, RunFolderBusy, hold_run_folder, read_holder
from raumvo_jax.train.loop import _truncate_log

_HOLDER = textwrap.dedent("""
    import sys, time
    from raumvo_jax.train._lock import hold_run_folder
    with hold_run_folder(sys.argv[1]):
        print("held", flush=True)
        time.sleep(120)
""")


@pytest.fixture
def holder(tmp_path):
    """A second process holding ``tmp_path / "run"``; yields (process, workdir)."""
    workdir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(workdir)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc, workdir
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_a_second_run_is_refused_naming_the_holder(holder):
    proc, workdir = holder
    with pytest.raises(RunFolderBusy) as info:
        with hold_run_folder(workdir):
            pass
    line = str(info.value)
    assert "\n" not in line
    assert line.startswith(f"--workdir {workdir}: in use by another `raumvo train` (pid {proc.pid} on host "
                           f"{socket.gethostname()}, started ")
    assert f"lock {workdir / LOCK_NAME}" in line and line.endswith("wait until it ends or use another --workdir")
    assert read_holder(workdir / LOCK_NAME)["pid"] == proc.pid  # the holder's record left as it was


def test_a_killed_holder_leaves_a_stale_file_that_is_taken_over(holder):
    proc, workdir = holder
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert read_holder(workdir / LOCK_NAME)["pid"] == proc.pid  # no cleanup ran: the file stays
    notes = []
    with hold_run_folder(workdir, note=notes.append) as record:
        assert record["pid"] == os.getpid() and read_holder(workdir / LOCK_NAME)["pid"] == os.getpid()
    (note,) = notes
    assert f"the previous run (pid {proc.pid} on host" in note and "ended without releasing the folder" in note
    assert not (workdir / LOCK_NAME).exists()  # released: the file is gone, the folder stays (it existed)
    assert workdir.is_dir()


def test_a_clean_exit_removes_the_lock_and_a_folder_it_made(tmp_path):
    workdir = tmp_path / "new"
    with pytest.raises(ValueError, match="refused later"):
        with hold_run_folder(workdir):
            assert (workdir / LOCK_NAME).is_file()
            raise ValueError("refused later")  # a check after the lock: no folder left
    assert not workdir.exists()
    (workdir / "keep").mkdir(parents=True)
    with hold_run_folder(workdir):
        pass
    assert sorted(p.name for p in workdir.iterdir()) == ["keep"]


def test_a_fresh_record_of_another_host_is_refused_even_when_the_lock_is_granted(tmp_path):
    """NFS mounted with local locks: the flock is granted on both hosts; the holder's heartbeat
    (the file's mtime) tells that the other host's run is alive."""
    workdir = tmp_path / "run"
    workdir.mkdir()
    path = workdir / LOCK_NAME
    path.write_text(json.dumps({"pid": 4242, "host": "elsewhere", "started": time.time() - 60}))
    with pytest.raises(RunFolderBusy, match=r"pid 4242 on host elsewhere.*does not share locks between hosts"):
        with hold_run_folder(workdir):
            pass
    assert read_holder(path)["host"] == "elsewhere"
    old = time.time() - _lock.STALE_AFTER_S - 5
    os.utime(path, (old, old))  # its heartbeat stopped: a crashed host
    with hold_run_folder(workdir, note=lambda line: None):
        assert read_holder(path)["host"] == socket.gethostname()


def test_truncate_log_keeps_one_record_per_step(tmp_path):
    """Two runs that wrote into one folder at once repeat steps; the next start repairs the log."""
    path = tmp_path / "metrics_steps.jsonl"
    records = [{"step": s, "run": r} for s, r in ((1, "a"), (2, "a"), (1, "b"), (2, "b"), (3, "a"), (3, "b"), (5, "a"))]
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + '{"step": 6, "ha')
    _truncate_log(path, "step", 4)
    kept = [json.loads(x) for x in path.read_text().splitlines()]
    assert kept == [{"step": 1, "run": "b"}, {"step": 2, "run": "b"}, {"step": 3, "run": "b"}]
