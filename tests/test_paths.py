"""Inputs are read-only and sequence names are plain numbers (``raumvo_jax._paths``), in every command.

Each case runs the command through ``raumvo_jax.cli.main``, expects one error line, exit 2, and
checks that the inputs' tree (every file's content, every link) is the same before and after,
and that the refused output was not created.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from raumvo_jax import cli
from raumvo_jax._errors import UserError
from raumvo_jax._paths import check_outputs, sequence_name, sequence_names
from raumvo_jax.eval import write_kitti_poses
from test_features_cache import make_sequence


def tree_digest(*roots) -> dict:
    """{path: sha256 of the content | 'link:TARGET' | 'dir'} of everything under ``roots``."""
    out = {}
    for root in roots:
        for folder, dirs, files in os.walk(root):
            for name in dirs + files:
                p = os.path.join(folder, name)
                if os.path.islink(p):
                    out[p] = "link:" + os.readlink(p)
                elif os.path.isdir(p):
                    out[p] = "dir"
                else:
                    with open(p, "rb") as f:
                        out[p] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture
def world(tmp_path, monkeypatch):
    """``W``: a 5-frame KITTI layout (sequence 00, poses, an empty matches/ folder); ``R``: a run
    folder; ``P``: predictions; ``weights``: the weights cache ($RAUMVO_WEIGHTS)."""
    w = tmp_path / "W"
    make_sequence(w, name="00", frames=5)
    (w / "poses").mkdir()
    write_kitti_poses(w / "poses" / "00.txt", np.tile(np.eye(4), (5, 1, 1)))
    (w / "matches").mkdir()
    run = tmp_path / "R"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}\n")
    pred = tmp_path / "P"
    pred.mkdir()
    write_kitti_poses(pred / "00.txt", np.tile(np.eye(4), (5, 1, 1)))
    weights = tmp_path / "weights"
    (weights / "disk+lightglue").mkdir(parents=True)
    (weights / "disk+lightglue" / "disk.npz").write_bytes(b"weights")
    monkeypatch.setenv("RAUMVO_WEIGHTS", str(weights))
    return tmp_path


def _refused(capsys, root, argv, expected: str, created=None):
    """Run ``argv``: one error line containing ``expected``, exit 2, inputs unchanged, ``created`` absent."""
    before = tree_digest(root)
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith(f"raumvo {argv[0]}: error: "), err
    assert expected in err[0], err[0]
    assert tree_digest(root) == before
    if created is not None:
        assert not os.path.lexists(created)
    return err[0]


def test_sequence_names():
    assert sequence_name("9") == "09" and sequence_name("10") == "10"
    assert sequence_names(["00", "9"]) == ["00", "09"]
    for bad in ("../../W/sequences/00", "00/../01", "", "123", "a", "-1", " 1", "0x1"):
        with pytest.raises(UserError, match=r"^--seqs: .* is not a sequence number like 09$"):
            sequence_name(bad)


def test_check_outputs_forms(tmp_path, monkeypatch):
    monkeypatch.setenv("RAUMVO_WEIGHTS", str(tmp_path / "weights"))
    data = tmp_path / "W"
    (data / "poses").mkdir(parents=True)
    check_outputs({"--out": tmp_path / "out"}, {"--data": data})  # beside the data: fine
    check_outputs({"--out": tmp_path}, {"--data": data})  # a folder above an input: written into, not replaced
    check_outputs({"--out": data / "matches"}, {"--data": data}, allowed=[data / "matches"])
    check_outputs({"--out": None}, {"--data": None})
    with pytest.raises(UserError, match=r"^--out .*W/poses lies inside --data .*W: inputs are never written; "
                                        r"choose another --out$"):
        check_outputs({"--out": data / "poses"}, {"--data": data})
    with pytest.raises(UserError, match=r"^--out .*W/ is --data"):
        check_outputs({"--out": str(data) + "/"}, {"--data": data})
    with pytest.raises(UserError, match="lies inside the weights cache"):
        check_outputs({"--out": tmp_path / "weights" / "x"}, {})
    with pytest.raises(UserError, match=r"would be replaced, but it holds --data"):
        check_outputs({"--out": tmp_path}, {"--data": data}, replaced=[tmp_path])
    # a link from the output into the data is followed; a link named like the allowed folder too
    os.symlink(data / "poses", tmp_path / "link")
    with pytest.raises(UserError, match=r"--out .*link/x \(resolves to .*W/poses/x\) lies inside --data"):
        check_outputs({"--out": tmp_path / "link" / "x"}, {"--data": data})
    os.symlink(data / "poses", data / "matches")
    with pytest.raises(UserError, match="lies inside --data"):
        check_outputs({"--out": data / "matches"}, {"--data": data}, allowed=[data / "matches"])


def _odometry(world, out, *extra):
    return ["odometry", "--checkpoint", world / "R", "--data", world / "W", "--seqs", "00", "--mode", "pose_net",
            "--out", out, "--no-progress", *extra]


@pytest.mark.parametrize("case", ["poses", "root", "dot", "matches", "checkpoint", "link", "weights"])
def test_odometry_never_writes_into_its_inputs(world, capsys, monkeypatch, case):
    w = world / "W"
    out = {"poses": w / "poses", "root": w, "dot": ".", "matches": w / "matches" / "odo",
           "checkpoint": world / "R", "link": world / "link" / "odo", "weights": world / "weights" / "odo"}[case]
    if case == "dot":
        monkeypatch.chdir(w / "sequences")
    if case == "link":
        os.symlink(w / "poses", world / "link")
    label = {"checkpoint": "--checkpoint", "weights": "the weights cache"}.get(case, "--data")
    _refused(capsys, world, _odometry(world, out), f"{label} ",
             created=None if case in ("poses", "root", "dot", "checkpoint", "link") else out)


def test_odometry_refuses_a_sequence_name_that_escapes(world, capsys):
    _refused(capsys, world, _odometry(world, world / "out")[:6] + ["../../W/sequences/00", "--out", world / "out"],
             "--seqs: '../../W/sequences/00' is not a sequence number like 09", created=world / "out")


def test_match_never_writes_into_its_inputs(world, capsys):
    w = world / "W"
    base = ["match", "--data", w, "--image-size", 64, 48, "--no-progress"]
    _refused(capsys, world, base + ["--seqs", "../../W/sequences/00", "--out", world / "M"],
             "--seqs: '../../W/sequences/00' is not a sequence number like 09", created=world / "M")
    _refused(capsys, world, base + ["--seqs", "00", "--out", w / "poses"], "--out ")
    _refused(capsys, world, base + ["--seqs", "00", "--out", w], f"--out {w} is --data {w}")
    _refused(capsys, world, base + ["--seqs", "00", "--out", w / "sequences" / "00"], "lies inside --data")
    _refused(capsys, world, base + ["--seqs", "00", "--out", world / "weights"], "is the weights cache")
    (w / "matches").rmdir()
    os.symlink(w / "sequences", w / "matches")  # the default cache folder, a link into the data
    _refused(capsys, world, base + ["--seqs", "00"], "lies inside --data")


def test_evaluate_never_writes_into_its_inputs(world, capsys):
    w = world / "W"
    base = ["evaluate", "--gt", w / "poses", "--pred", world / "P", "--no-plots"]
    _refused(capsys, world, base + ["--out", w / "poses"], f"--out {w / 'poses'} is --gt")
    _refused(capsys, world, base + ["--out", world / "P" / "eval"], "lies inside --pred", created=world / "P" / "eval")
    _refused(capsys, world, base + ["--seqs", "../00", "--out", world / "E"], "is not a sequence number",
             created=world / "E")


def test_depth_never_writes_into_its_inputs(world, capsys):
    w = world / "W"
    base = ["depth", "--checkpoint", world / "R", "--data", w, "--seqs", "00", "--no-progress"]
    _refused(capsys, world, base + ["--out", w / "sequences"], "lies inside --data")
    _refused(capsys, world, base + ["--out", world / "R" / "depth"], "lies inside --checkpoint",
             created=world / "R" / "depth")
    # a data root called 00 inside --out: OUT/00 would be replaced by the depth maps of sequence 00
    os.rename(w, world / "00")
    _refused(capsys, world, ["depth", "--checkpoint", world / "R", "--data", world / "00", "--seqs", "00",
                             "--out", world, "--no-progress"], "would be replaced, but it holds --data")
    _refused(capsys, world, base[:6] + ["../00", "--out", world / "D"], "is not a sequence number", created=world / "D")


def test_train_never_writes_into_its_inputs(world, capsys):
    w = world / "W"
    base = ["train", "--config", "smoke", "--data", w, "--no-progress"]
    _refused(capsys, world, base + ["--workdir", w], f"--workdir {w} is --data")
    _refused(capsys, world, base + ["--workdir", w / "matches" / "run"], "lies inside --data",
             created=w / "matches" / "run")
    _refused(capsys, world, base + ["--workdir", world / "M" / "run", f"--config.data.matches={world / 'M'}"],
             "lies inside config data.matches", created=world / "M")
    _refused(capsys, world, base + ["--workdir", world / "run2", "--config.eval.sequences=['../../W/poses/00']"],
             "eval.sequences", created=world / "run2")


def test_synth_and_demo_never_write_into_the_weights_cache(world, capsys):
    weights = world / "weights"
    _refused(capsys, world, ["synth", "--out", weights / "world", "--sequences", 1, "--frames", 3, "--size", "64x32",
                             "--quiet"], "lies inside the weights cache", created=weights / "world")
    _refused(capsys, world, ["demo", "--out", world, "--fresh", "--no-progress"],
             "would be replaced, but it holds the weights cache")
