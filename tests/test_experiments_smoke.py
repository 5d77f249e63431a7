"""Every experiment script runs end to end on the smoke world (tiny: 64x32, a few frames,
the smoke network) and writes its tables, plots and JSON record where it says.

The world, its matches and the smoke checkpoint are made once for the module (the scripts
share them through ``--work``, as they do for a user).
"""

from __future__ import annotations

import csv
import json
import pathlib
import sys

import pytest

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _jax_cache import cache_dir, compilation_cache  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def _compile_once(tmp_path_factory):
    with compilation_cache(cache_dir(tmp_path_factory)):
        yield


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("experiments_work")


def _run(module_name, work, out, *extra, config=None):
    module = __import__(module_name)
    argv = ["--world", "smoke", "--work", str(work), "--out", str(out), "--no-progress", *extra]
    return module.main(argv) if config is None else module.main(argv, config)


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_main_table_writes_ours_and_the_papers_rows(work, tmp_path, capsys):
    result = _run("main_table", work, tmp_path)
    out = capsys.readouterr().out
    assert str(tmp_path / "main_table.md") in out  # it says where the results are
    rows = _table(tmp_path / "main_table.csv")
    ours = [r for r in rows if r["source"] == "ours"]
    assert {r["method"] for r in ours} == {"Simple-Mono-VO", "RAUM-VO"}
    ate = [float(r["09"]) for r in ours if r["metric"] == "ate"]
    assert len(ate) == 2 and all(v >= 0 for v in ate)
    paper = [r for r in rows if r["source"] == "paper" and r["method"] == "RAUM-VO" and r["metric"] == "t_err"]
    assert float(paper[0]["09"]) == 2.927  # the published block, under its own columns
    assert (tmp_path / "main_table_09.png").stat().st_size > 0
    record = json.loads((tmp_path / "main_table.json").read_text())
    assert set(record["fallbacks"]["RAUM-VO"]["09"]["rotation_source"]) <= {"f2f", "pose_net"}
    assert result["scores"]["RAUM-VO"]["sequences"]["09"]["frames"] == 8
    # the second table: both checkpoints' depth against the world's exact depth, both scalings
    assert "| 09 RAUM-VO | sequence_median |" in (tmp_path / "main_table.md").read_text()
    for label in ("Simple-Mono-VO", "RAUM-VO"):
        for scaling in ("median", "sequence_median"):
            depth = record["depth"][label]["09"][scaling]
            assert depth["num_images"] == 8 and 0.0 < depth["abs_rel"] and 0.0 <= depth["a1"] <= 1.0
    # two checkpoints, two depth networks: not the same numbers
    assert record["depth"]["Simple-Mono-VO"]["09"]["median"] != record["depth"]["RAUM-VO"]["09"]["median"]


def test_depth_table_says_no_ground_truth_where_a_sequence_has_none():
    import _common

    scores = {"median": {**dict.fromkeys(("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"), 0.5),
                         "scale_median": 1.0, "scale_std": 0.0, "num_images": 3, "num_pixels": 30}}
    text = _common.depth_table({"RAUM-VO": {"09": scores, "10": None}, "Simple-Mono-VO": {"09": None, "10": None}})
    assert "| 09 RAUM-VO | median | 0.500 |" in text and "09 Simple-Mono-VO" not in text
    assert "no ground truth for sequence(s) 09, 10." in text
    assert _common.depth_table({"RAUM-VO": {"00": None}}).strip().endswith("no ground truth for sequence(s) 00.")


def test_gt_rotation_substitution_removes_the_rotation_error(work, tmp_path):
    result = _run("gt_substitution", work, tmp_path)
    scores = result["scores"]
    # Ground-truth rotations in every pair: the rotation part of every RPE term is exactly gt's.
    assert scores["Ground-truth rotation"]["sequences"]["09"]["rpe_rot"] < 1e-3
    assert (tmp_path / "gt_substitution.md").exists()


def test_f2f_init_table_has_the_three_starts(work, tmp_path):
    _run("f2f_init", work, tmp_path)
    rows = _table(tmp_path / "f2f_init.csv")
    assert {r["method"] for r in rows if r["source"] == "ours"} == {
        "Identity", "Constant motion", "Pose network (RAUM-VO)"}
    solver = _table(tmp_path / "f2f_init_solver.csv")
    assert {r["metric"] for r in solver} == {"f2f_failed_pct", "f2f_mean_steps"}


@pytest.mark.parametrize("name, labels", [
    ("pnp_vs_posenet", {"Pose network (Simple-Mono-VO)", "PnP", "F2F rotation, PnP translation",
                        "F2F rotation, pose-network translation"}),
    ("scale_alignment", {"F2F translation", "Essential-matrix translation", "Pose network (RAUM-VO)"}),
])
def test_pnp_and_scale_alignment_tables(work, tmp_path, name, labels):
    pytest.importorskip("raumvo_jax.f2f.baselines", reason="PnP / five-point / scale alignment not in this build")
    _run(name, work, tmp_path)
    rows = _table(tmp_path / f"{name}.csv")
    assert {r["method"] for r in rows if r["source"] == "ours"} == labels


def test_gradient_ablation_records_curves_and_final_errors(work, tmp_path):
    import f2f_grad_ablation

    config = dict(f2f_grad_ablation.CONFIG, adjoints=["stop"], warmup_steps=0, steps=2, log_every=2)
    result = _run("f2f_grad_ablation", work, tmp_path, config=config)
    curve = result["curves"]["stop"]
    assert len(curve["loss"]) == 2 and len(curve["rotation_grad_pose"]) == 1
    assert all(g >= 0 for g in curve["rotation_grad_pose"])
    assert (tmp_path / "f2f_grad_ablation_curves.png").stat().st_size > 0
    assert "ate" in {r["metric"] for r in _table(tmp_path / "f2f_grad_ablation.csv")}


def test_kitti_mode_puts_the_papers_numbers_beside_ours(work, tmp_path):
    """``--kitti ROOT --checkpoint RUN`` on a KITTI-layout root (the smoke world is one): the
    published numbers share our columns, no separate block; bad inputs are named first."""
    import _common

    root, checkpoint = _common.prepare_synthetic(work / "smoke", _common.WORLDS["smoke"], progress=False)
    main_table = __import__("main_table")
    with pytest.raises(SystemExit):  # argparse: --kitti needs --checkpoint
        main_table.main(["--kitti", root, "--out", str(tmp_path), "--no-progress"])
    with pytest.raises(FileNotFoundError, match="42.txt"):
        main_table.main(["--kitti", root, "--checkpoint", checkpoint, "--seqs", "42", "--out", str(tmp_path)])
    result = main_table.main(["--kitti", root, "--checkpoint", checkpoint, "--seqs", "09", "--out", str(tmp_path),
                              "--no-progress"])
    rows = _table(tmp_path / "main_table.csv")
    assert list(rows[0])[3:] == ["09"]  # one sequence: no averages
    paper = {r["method"]: r for r in rows if r["source"] == "paper" and r["metric"] == "t_err"}
    assert float(paper["RAUM-VO"]["09"]) == 2.927 and float(paper["VISO2"]["09"]) == 18.06
    ours = [r for r in rows if r["source"] == "ours" and r["metric"] == "t_err"]
    assert [r["method"] for r in ours] == ["Simple-Mono-VO", "RAUM-VO"]
    text = (tmp_path / "main_table.md").read_text()
    assert "KITTI" in text and "not comparable" not in text
    assert result["scores"]["RAUM-VO"]["sequences"]["09"]["frames"] == 8


def test_world_root_runs_on_a_world_rendered_beforehand(work, tmp_path):
    """``--world-root ROOT --checkpoint RUN``: a world of `raumvo synth` + `raumvo match` and a
    model of `raumvo train` (the learning check's), scored as a synthetic world."""
    import _common

    root, checkpoint = _common.prepare_synthetic(work / "smoke", _common.WORLDS["smoke"], progress=False)
    gt_substitution = __import__("gt_substitution")
    with pytest.raises(SystemExit):  # needs --checkpoint
        gt_substitution.main(["--world-root", root, "--out", str(tmp_path), "--no-progress"])
    with pytest.raises(FileNotFoundError, match="synth.json"):
        gt_substitution.main(["--world-root", str(tmp_path), "--checkpoint", checkpoint, "--out", str(tmp_path)])
    result = gt_substitution.main(["--world-root", root, "--checkpoint", checkpoint, "--out", str(tmp_path),
                                   "--no-progress"])
    assert list(result["scores"]["Simple-Mono-VO"]["sequences"]) == ["09"]  # the world's test split
    assert "not comparable" in (tmp_path / "gt_substitution.md").read_text()


def test_learning_check_scores_each_checkpoint_against_constant_velocity(work, tmp_path, capsys):
    import _common

    learning_check = __import__("learning_check")
    root, checkpoint = _common.prepare_synthetic(work / "smoke", _common.WORLDS["smoke"], progress=False)
    out = tmp_path / "check.json"
    assert learning_check.main(["--run", checkpoint, "--data", root, "--seqs", "09", "--out", str(out)]) == 0
    assert "constant_velocity" in capsys.readouterr().out
    record = json.loads(out.read_text())["learning_check"]
    assert set(record) == {"constant_velocity", "simple_mono_vo", "raumvo_network", "raumvo"}
    assert record["raumvo"]["f2f_success"] > 0  # the smoke world has matches: F2F's rotations were used
    assert record["raumvo_network"]["f2f_success"] is None
    assert json.loads(out.read_text())["f2f_robust"] is None  # the run's own (plain) F2F
    for label, scores in record.items():
        assert scores["ate"] >= 0 and set(scores["sequences"]) == {"09"}, label
    # depth beside the odometry: one depth network per checkpoint (raumvo_network is raumvo's)
    assert record["constant_velocity"]["depth"] is None
    assert record["raumvo_network"]["depth"] == record["raumvo"]["depth"]
    for label in ("simple_mono_vo", "raumvo"):
        depth = record[label]["depth"]
        assert set(depth) == {"median", "sequence_median", "sequences"} and set(depth["sequences"]) == {"09"}
        assert depth["median"]["abs_rel"] == depth["sequences"]["09"]["median"]["abs_rel"] > 0
    # the straight constant-velocity line and the network's trajectories are different estimates
    assert record["constant_velocity"]["ate"] != record["raumvo"]["ate"]
