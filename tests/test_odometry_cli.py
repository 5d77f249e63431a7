"""``raumvo odometry``: bad input is refused with one line, before any work."""

from __future__ import annotations

import cv2
import numpy as np

from raumvo_jax import cli


def _folder(tmp_path, count, size=(64, 32)):
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(count):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    return folder


def _run(capsys, *argv):
    code = cli.main(["odometry", *map(str, argv)])
    return code, capsys.readouterr().err


def test_images_folder_with_one_image_is_refused(tmp_path, capsys):
    folder = _folder(tmp_path, 1)
    code, err = _run(capsys, "--checkpoint", tmp_path / "nope", "--images", folder, "--intrinsics", 50, 50, 32, 16,
                     "--mode", "pose_net", "--out", tmp_path / "out")
    assert code == 2 and "1 frame(s)" in err and str(folder) in err
    assert not (tmp_path / "out").exists()


def test_intrinsics_that_do_not_fit_the_images_are_refused(tmp_path, capsys):
    folder = _folder(tmp_path, 3)
    # cx = 607 belongs to a 1241-pixel-wide KITTI frame, not to these 64x32 images
    code, err = _run(capsys, "--checkpoint", tmp_path / "nope", "--images", folder, "--intrinsics", 718, 718, 607, 185,
                     "--mode", "pose_net", "--out", tmp_path / "out")
    assert code == 2 and "principal point" in err and "64x32" in err


def test_missing_matches_say_how_to_make_them(tmp_path, capsys):
    folder = _folder(tmp_path, 3)
    code, err = _run(capsys, "--checkpoint", tmp_path / "nope", "--images", folder, "--intrinsics", 50, 50, 32, 16,
                     "--mode", "raumvo", "--out", tmp_path / "out")
    assert code == 2 and "raumvo match" in err and "--matcher" in err


def test_images_need_intrinsics(tmp_path, capsys):
    folder = _folder(tmp_path, 3)
    code, err = _run(capsys, "--checkpoint", tmp_path / "nope", "--images", folder, "--out", tmp_path / "out")
    assert code == 2 and "--intrinsics" in err


def test_a_checkpoint_folder_that_is_not_a_run_is_one_line(tmp_path, capsys):
    folder = _folder(tmp_path, 3)
    missing = tmp_path / "nope"
    code, err = _run(capsys, "--checkpoint", missing, "--images", folder, "--intrinsics", 50, 50, 32, 16,
                     "--mode", "pose_net", "--out", tmp_path / "out")
    assert code == 2 and err.strip() == f"raumvo odometry: error: load_model: checkpoint folder not found: {missing}"
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "config.json").write_text('{"model": ')
    code, err = _run(capsys, "--checkpoint", damaged, "--images", folder, "--intrinsics", 50, 50, 32, 16,
                     "--mode", "pose_net", "--out", tmp_path / "out")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"--checkpoint {damaged}: not a usable `raumvo train` run ({damaged / 'config.json'}: not JSON" in err
    assert not (tmp_path / "out").exists()
