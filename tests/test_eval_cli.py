"""``raumvo evaluate``: outputs, metrics.json shape, and bad input leaving OUT_DIR untouched."""

import json
import os
import re
import stat

import numpy as np
import pytest
from eval_synthetic import drive, perturb

from raumvo_jax.cli import main
from raumvo_jax.eval import evaluate_sequence, read_kitti_poses, write_kitti_poses

SEQUENCE_KEYS = {"t_err", "r_err", "ate", "rpe_trans", "rpe_rot", "frames", "length_m"}


@pytest.fixture
def folders(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gts = {}
    for i, name in enumerate(["04", "09"]):
        gts[name] = drive(150, seed=i)
        write_kitti_poses(gt_dir / f"{name}.txt", gts[name])
        write_kitti_poses(pred_dir / f"{name}.txt", perturb(gts[name], 10 + i))
    return tmp_path, gt_dir, pred_dir, gts


def _run(tmp_path, gt_dir, pred_dir, *extra, out="out"):
    return main(["evaluate", "--gt", str(gt_dir), "--pred", str(pred_dir), "--out", str(tmp_path / out), *extra])


def test_writes_metrics_tables_plots(folders, capsys):
    tmp_path, gt_dir, pred_dir, gts = folders
    assert _run(tmp_path, gt_dir, pred_dir, "--align", "6dof") == 0
    out = tmp_path / "out"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["align"] == "6dof" and set(metrics["sequences"]) == {"04", "09"}
    for name, m in metrics["sequences"].items():
        assert SEQUENCE_KEYS <= set(m)
        assert isinstance(m["frames"], int) and m["frames"] == 150
        ref = evaluate_sequence(gts[name], read_kitti_poses(pred_dir / f"{name}.txt"), "6dof")
        assert m["ate"] == pytest.approx(ref["ate"], rel=1e-12)
    assert set(metrics["train_avg"]["sequences"]) == {"04"} and SEQUENCE_KEYS <= set(metrics["train_avg"])
    assert metrics["total_avg"]["frames"] == 300
    assert {p.name for p in out.iterdir()} == {"metrics.json", "metrics.md", "metrics.csv", "metrics.tex", "plots", "trajectories"}
    assert len(list((out / "plots").glob("*.png"))) == 6
    assert {p.name for p in (out / "trajectories").iterdir()} == {"04.txt", "04.tum", "09.txt", "09.tum"}
    printed = capsys.readouterr().out
    assert printed.startswith("| metric (6dof) | 04 | 09 | Train Avg. | Tot. Avg. |")
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging left


def test_seqs_and_no_plots_into_existing_folder(folders):
    tmp_path, gt_dir, pred_dir, _ = folders
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "9", "--no-plots") == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert list(metrics["sequences"]) == ["09"] and metrics["train_avg"] is None
    assert (tmp_path / "out" / "keep.txt").read_text() == "mine" and not (tmp_path / "out" / "plots").exists()


def _corrupt(path, line_no, new_line):
    lines = path.read_text().splitlines()
    lines[line_no - 1] = new_line
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda g, p: _corrupt(p / "09.txt", 5, "1 2 3"), r"pred/09\.txt:5: expected 12 or 13 values, got 3"),
        (lambda g, p: _corrupt(g / "04.txt", 7, " ".join(["nan"] * 12)), r"gt/04\.txt:7: non-finite value 'nan'"),
        (lambda g, p: (p / "04.txt").write_text(""), r"pred/04\.txt: empty file"),
        (lambda g, p: (p / "09.txt").write_text((p / "09.txt").read_text() * 2), r"pred/09\.txt: 300 poses, longer than the ground truth"),
        (lambda g, p: (g / "09.txt").unlink(), r"sequence 09: .*gt/09\.txt not found"),
        (lambda g, p: _corrupt(p / "09.txt", 8, " ".join(["0"] * 12)),
         r"pred/09\.txt:8: rotation block is not a rotation \(det 0"),
        (lambda g, p: _corrupt(g / "04.txt", 3, "-1 0 0 0 0 -1 0 0 0 0 -1 0"),  # a reflection
         r"gt/04\.txt:3: rotation block is not a rotation \(det -1"),
    ],
)
def test_bad_input_one_line_error_and_nothing_written(folders, capsys, damage, message):
    tmp_path, gt_dir, pred_dir, _ = folders
    damage(gt_dir, pred_dir)
    assert _run(tmp_path, gt_dir, pred_dir) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("raumvo evaluate: error: ")
    assert re.search(message, err[0]), err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt", "pred"]  # no OUT_DIR, no staging


def test_missing_requested_sequence(folders, capsys):
    tmp_path, gt_dir, pred_dir, _ = folders
    assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "05") == 2
    assert "sequence 05:" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_warnings_and_notices(folders, capsys):
    tmp_path, gt_dir, pred_dir, gts = folders
    pred = perturb(gts["09"], 3)[:120]
    pred[[10, 20], :3, :3] *= 1.1
    write_kitti_poses(pred_dir / "09.txt", pred)
    assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "09", "--no-plots") == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "2 of 120 pose(s) have a rotation block that is not a rotation" in err
    assert "note:" in err and "120 of the ground truth's 150 frames" in err
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["sequences"]["09"]["frames"] == 120


def test_non_finite_metric_is_refused_naming_the_key(folders, capsys, monkeypatch):
    """No NaN reaches metrics.json: the run stops before writing anything, naming the key."""
    from raumvo_jax.eval import _cli as eval_cli

    real = eval_cli.evaluate_sequence_detailed

    def with_nan(*args, **kwargs):
        ev = real(*args, **kwargs)
        ev.metrics["rpe_rot"] = float("nan")
        return ev

    monkeypatch.setattr(eval_cli, "evaluate_sequence_detailed", with_nan)
    tmp_path, gt_dir, pred_dir, _ = folders
    assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "09", "--no-plots") == 2
    err = capsys.readouterr().err.strip().splitlines()
    metrics_json = tmp_path / "out" / "metrics.json"
    assert err[-1] == f"raumvo evaluate: error: cannot write {metrics_json}: non-finite value nan at sequences.09.rpe_rot"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt", "pred"]


@pytest.mark.parametrize("mask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775)])
def test_outputs_get_the_umask(folders, mask, file_mode, dir_mode):
    """OUT_DIR (the renamed staging folder), its sub-folders and files: the umask's modes."""
    tmp_path, gt_dir, pred_dir, _ = folders
    old = os.umask(mask)
    try:
        assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "09", "--no-plots") == 0
    finally:
        os.umask(old)
    out = tmp_path / "out"
    assert stat.S_IMODE(out.stat().st_mode) == dir_mode
    for path in out.rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) == (dir_mode if path.is_dir() else file_mode), path
    assert {p.name for p in out.rglob("*")} >= {"metrics.json", "metrics.md", "trajectories", "09.txt", "09.tum"}


def test_a_constant_trajectory_is_one_line_naming_its_file(folders, capsys):
    """All positions equal: no scale for the 7-DoF alignment (it failed in align.umeyama naming no
    file, issue 22); one line naming the prediction, nothing written."""
    tmp_path, gt_dir, pred_dir, gts = folders
    pred = np.broadcast_to(np.eye(4), gts["09"].shape).copy()
    write_kitti_poses(pred_dir / "09.txt", pred)
    assert _run(tmp_path, gt_dir, pred_dir, "--seqs", "09", "--no-plots") == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"raumvo evaluate: error: {pred_dir / '09.txt'}: cannot evaluate sequence 09 with --align 7dof "
        f"(all source positions coincide; the scale is undefined)"]
    assert not (tmp_path / "out").exists()


def test_notices_inside_a_command_are_one_line_without_source(capsys, monkeypatch):
    """A notice raised with warnings.warn deep inside a command (as the per-epoch evaluation of
    ``raumvo train`` does): ``raumvo CMD: note: ...``, not ``file.py:305: EvaluationNotice: ...``
    and its source line."""
    import warnings

    from raumvo_jax.eval import _cli
    from raumvo_jax.eval.trajectory_io import EvaluationNotice

    def run(args):
        warnings.warn("the evaluated ground truth (6.6 m) has no segment of 100 m or more:\n t_err undefined",
                      EvaluationNotice, stacklevel=1)
        warnings.warn("a library's warning", UserWarning, stacklevel=1)
        return 0

    monkeypatch.setattr(_cli, "run", run)
    monkeypatch.delenv("RAUMVO_DEBUG", raising=False)
    assert main(["evaluate", "--gt", "g", "--pred", "p", "--out", "o"]) == 0
    assert capsys.readouterr().err.splitlines() == [
        "raumvo evaluate: note: the evaluated ground truth (6.6 m) has no segment of 100 m or more: t_err undefined",
        "raumvo evaluate: warning: a library's warning"]


def test_evaluate_imports_no_jax_and_forked_plots_match(folders):
    """A fresh ``raumvo evaluate`` never imports JAX (nor Flax, optax); its plots, drawn by forked
    workers where two CPUs are free, are byte for byte those of an in-process run (JAX loaded here,
    so drawn one after the other)."""
    import subprocess
    import sys

    tmp_path, gt_dir, pred_dir, _ = folders
    code = (
        "import sys; from raumvo_jax.cli import main; "
        f"rc = main(['evaluate', '--gt', {str(gt_dir)!r}, '--pred', {str(pred_dir)!r}, '--out', {str(tmp_path / 'fresh')!r}]); "
        "heavy = sorted(m for m in ('jax', 'jaxlib', 'flax', 'optax', 'optimistix') if m in sys.modules); "
        "print('HEAVY', heavy); sys.exit(rc)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout
    assert _run(tmp_path, gt_dir, pred_dir, out="here") == 0
    for rel in ["metrics.json", "metrics.md", "trajectories/04.txt", "trajectories/09.tum",
                *(f"plots/{n}_{kind}.png" for n in ("04", "09") for kind in ("trajectory", "segment_errors", "rotation_errors"))]:
        assert (tmp_path / "fresh" / rel).read_bytes() == (tmp_path / "here" / rel).read_bytes(), rel


def test_every_public_eval_name_resolves_from_its_home():
    """raumvo_jax.eval imports lazily from a name -> submodule table: each name must live there."""
    import importlib

    import raumvo_jax.eval as ev

    for name, home in ev._HOMES.items():
        module = importlib.import_module(f"raumvo_jax.eval.{home}")
        assert name in vars(module), (name, home)
        assert getattr(ev, name) is vars(module)[name]
    assert sorted(ev.__all__) == sorted(ev._HOMES) and set(ev.__all__) <= set(dir(ev))
