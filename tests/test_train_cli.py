"""``raumvo train``: everything refused before a file is written, one run per folder, stops that say
where to resume (issue 22). Through ``raumvo_jax.cli.main``; no test here trains a step (the
refusals come first; the SIGTERM test replaces the training by a stand-in that is killed)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import warnings

import jax
import pytest
import test_train_loop

from raumvo_jax import cli, configs
from raumvo_jax.train.checkpoint import save_checkpoint, write_run_config
from raumvo_jax.train.state import create_train_state

world = test_train_loop.world  # 1 sequence of 8 frames, 64x32, no match cache
NO_ROTATION = "--config.loss.rotation=0"  # phase 2 without matches: the runs below need no cache


def _digests(folder) -> dict:
    """Every file under ``folder`` -> sha256 (what "inputs unchanged" compares)."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = hashlib.sha256(f.read()).hexdigest()
    return out


def _train(capsys, world, workdir, *overrides, config="smoke"):
    code = cli.main(["train", "--config", str(config), "--data", str(world), "--workdir", str(workdir),
                     "--no-progress", *overrides])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("override, message", [
    ("--config.data.image_size=[63,31]", "raumvo_jax/configs/smoke.py: data.image_size: entries must be multiples "
                                         "of 32 (the networks halve the size five times), e.g. [64, 32], got [63, 31]"),
    ("--config.data.image_size=[100000,100000]", "raumvo_jax/configs/smoke.py: data.image_size: entries must be at "
                                                 "most 8192, got [100000, 100000]"),
    ("--config.train.batch_size=8", "raumvo_jax/configs/smoke.py: train.batch_size: must be <= "
                                    "train.samples_per_epoch 4 (an epoch of whole batches), got 8"),
])
def test_config_values_that_failed_later_are_refused_before_the_folder(world, tmp_path, capsys, override, message):
    before = _digests(world)
    code, err = _train(capsys, world, tmp_path / "run", override)
    assert code == 2
    assert err[-1].startswith("raumvo train: error: ") and err[-1].endswith(message), err
    assert len([line for line in err if "error" in line]) == 1
    assert not (tmp_path / "run").exists() and _digests(world) == before


def test_a_step_that_cannot_fit_the_memory_is_refused(world, tmp_path, capsys, monkeypatch):
    from raumvo_jax.train import preflight

    monkeypatch.setattr(preflight, "host_memory", lambda: 2 ** 30)
    code, err = _train(capsys, world, tmp_path / "run", "--config.data.image_size=[8192,4096]")
    assert code == 2
    assert err == ["raumvo train: error: raumvo_jax/configs/smoke.py: data.image_size [8192, 4096] with "
                   "train.batch_size 2 needs at least 5.1 GiB for one training step, the host has 1.0 GiB; "
                   "lower data.image_size or train.batch_size"]
    assert not (tmp_path / "run").exists()


def test_a_cache_that_does_not_fit_is_refused_before_config_json(world, tmp_path, capsys):
    from raumvo_jax.features import get_matcher
    from raumvo_jax.features.cache import build_match_cache

    build_match_cache(world, "00", get_matcher("sift"), image_size=(64, 64), out_dir=tmp_path / "m", progress=False)
    code, err = _train(capsys, world, tmp_path / "run", f"--config.data.matches={tmp_path / 'm'}")
    assert code == 2
    assert err == ["raumvo train: error: loader: match source of sequence 00 is for images of 64x64, "
                   "the sequence has 64x32"]
    assert not (tmp_path / "run").exists()


def test_phase_2_without_usable_matches_is_refused_and_a_low_share_noted(world, tmp_path, capsys):
    from raumvo_jax.features import get_matcher
    from raumvo_jax.features.cache import build_match_cache, load_match_cache
    from raumvo_jax.train._matched import MatchedPairsNotice, check_matched_pairs, usable_pairs

    path = build_match_cache(world, "00", get_matcher("sift", max_keypoints=2), image_size=(64, 32),
                             out_dir=tmp_path / "m", progress=False)
    cache = load_match_cache(path)
    assert not usable_pairs(cache, 0.9, 32, 4).any()  # 2 keypoints: never the 4 matches F2F needs
    code, err = _train(capsys, world, tmp_path / "run", f"--config.data.matches={tmp_path / 'm'}")
    assert code == 2
    assert err == [f"raumvo train: error: 0 of {cache.num_pairs} cached training pairs (0%) have f2f.min_matches 4 "
                   f"matches above data.match_threshold 0.9 (worst {path}: 0 of {cache.num_pairs}): below "
                   f"data.min_matched_fraction 0.5, phase 2 would train without its rotation loss; match with "
                   f"another matcher or set --config.data.min_matched_fraction=0"]
    assert not (tmp_path / "run").exists()
    lenient = configs.load("smoke", ["data.min_matched_fraction=0"])
    with pytest.warns(MatchedPairsNotice, match=r"^0 of .* the others train phase 2 without the rotation loss$"):
        assert check_matched_pairs([cache], lenient) == 0.0
    no_rotation = configs.load("smoke", ["loss.rotation=0"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_matched_pairs([cache], no_rotation) is None  # phase 2 does not use them


@pytest.fixture
def fresh_run(tmp_path):
    """A run folder of the smoke config with an initial ``latest`` checkpoint (no training)."""
    config = configs.load("smoke", [NO_ROTATION[len("--config."):]])
    run = tmp_path / "run"
    write_run_config(run, config)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    save_checkpoint(run, "latest", state, {"epoch": 0})
    return run


def test_resuming_a_damaged_checkpoint_is_one_line(world, fresh_run, capsys):
    import shutil

    step = fresh_run / "checkpoints" / "latest" / "0"
    shutil.rmtree(step / "state")
    before = _digests(fresh_run)
    code, err = _train(capsys, world, fresh_run, NO_ROTATION)
    assert code == 2
    assert err == [f"raumvo train: error: {step.absolute()}: damaged 'latest' checkpoint: its 'state' item is "
                   f"missing (no folder {step.absolute() / 'state'})"]
    assert _digests(fresh_run) == before  # config.json rewritten the same, no lock file left


_TERMINATED = textwrap.dedent("""
    import os, signal, sys, time
    from raumvo_jax import cli, evaluation

    def train_evaluated(config, data, workdir, **kwargs):
        print("training", flush=True)
        time.sleep(120)

    evaluation.train_evaluated = train_evaluated
    sys.exit(cli.main(["train", "--config", "smoke", "--data", sys.argv[1], "--workdir", sys.argv[2], "--no-progress",
                       "--config.loss.rotation=0"]))
""")


def test_sigterm_says_where_to_resume_and_releases_the_folder(world, fresh_run):
    proc = subprocess.Popen([sys.executable, "-c", _TERMINATED, str(world), str(fresh_run)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "training"
        assert (fresh_run / "train.lock").is_file()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM
    assert err.strip().splitlines() == [
        f"raumvo train: terminated (SIGTERM); the same command resumes from step 0 "
        f"({fresh_run / 'checkpoints' / 'latest'}; later steps are trained again)"]
    assert not (fresh_run / "train.lock").exists()


def test_a_second_run_on_a_held_folder_is_refused(world, fresh_run, capsys):
    before = _digests(fresh_run)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom raumvo_jax.train._lock import "
                               "hold_run_folder\nwith hold_run_folder(sys.argv[1]):\n    print('held', flush=True)\n"
                               "    time.sleep(120)\n", str(fresh_run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = _train(capsys, world, fresh_run, NO_ROTATION)
    finally:
        holder.kill()
        holder.wait()
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"raumvo train: error: --workdir {fresh_run}: in use by another `raumvo train` "
                             f"(pid {holder.pid} on host "), err
    after = _digests(fresh_run)
    assert after.pop("train.lock") and after == before  # the holder's (stale) lock file, nothing else
