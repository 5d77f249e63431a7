"""``raumvo_jax._atomic``: modes follow the umask, OS errors name the final path, JSON refuses NaN.

Checked against the kernel itself: the expected mode of a written file is that of a file made
by plain ``open(path, "w")`` in the same folder under the same umask.
"""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from _os_errors import NO_PERMISSIONS, permissions_enforced, run_with_file_size_limit

from raumvo_jax._atomic import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    check_finite_json,
    first_non_finite,
    make_temp_dir,
)


@pytest.fixture
def umask():
    """Set the process umask for one test, and restore it."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda value: os.umask(value)
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask, file_mode, dir_mode",
                         [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775), (0o077, 0o600, 0o700)])
def test_modes_follow_the_umask(tmp_path, umask, mask, file_mode, dir_mode):
    umask(mask)
    atomic_write_text(tmp_path / "a.txt", "x\n")
    atomic_write_json(tmp_path / "sub" / "b.json", {"k": 1})  # the folder is created too
    with atomic_path(tmp_path / "c.npz", suffix=".npz") as tmp:
        np.savez(tmp, x=np.zeros(3))
    staged = make_temp_dir(tmp_path / "out")
    with open(tmp_path / "plain.txt", "w") as f:  # the kernel's answer for this umask
        f.write("x")
    os.mkdir(tmp_path / "plain_dir")
    assert _mode(tmp_path / "plain.txt") == file_mode and _mode(tmp_path / "plain_dir") == dir_mode
    for name in ("a.txt", "sub/b.json", "c.npz"):
        assert _mode(tmp_path / name) == file_mode, name
    assert _mode(tmp_path / "sub") == dir_mode and _mode(staged) == dir_mode
    assert os.path.basename(staged).startswith(".out.") and os.path.dirname(staged) == str(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".") and p != staged) == [
        os.path.basename(staged)
    ]  # no temporary file left


def test_replace_keeps_old_content_on_error(tmp_path):
    path = tmp_path / "a.txt"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("writer failed")
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_output_that_is_a_folder_names_the_output(tmp_path):
    (tmp_path / "a.txt").mkdir()
    with pytest.raises(IsADirectoryError) as info:
        atomic_write_text(tmp_path / "a.txt", "x")
    assert info.value.filename == str(tmp_path / "a.txt") and info.value.filename2 is None
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]  # the temporary file is gone


def test_parent_that_is_a_file(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(NotADirectoryError) as info:
        atomic_write_text(tmp_path / "f" / "sub" / "a.txt", "x")
    assert info.value.filename == str(tmp_path / "f" / "sub")
    with pytest.raises(OSError) as info:
        make_temp_dir(tmp_path / "f" / "out")
    assert str(tmp_path / "f") in info.value.filename


@pytest.mark.skipif(not permissions_enforced(), reason=NO_PERMISSIONS)
def test_folder_without_write_permission_names_the_output(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(PermissionError) as info:
            atomic_write_text(folder / "a.txt", "x")
        assert info.value.filename == str(folder / "a.txt")
        with pytest.raises(PermissionError) as info:
            make_temp_dir(folder / "out")
        assert info.value.filename == str(folder / "out")
    finally:
        folder.chmod(0o755)


def test_full_disk_names_the_output_and_leaves_the_old_file(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("old\n")
    code = """
        from raumvo_jax._atomic import atomic_write_text
        try:
            atomic_write_text(sys.argv[1], "x" * 100000)
        except OSError as exc:
            print(type(exc).__name__, exc.errno, exc.filename)
    """
    done = run_with_file_size_limit(1000, code, path)
    assert done.returncode == 0, done.stderr
    kind, number, name = done.stdout.split()
    assert kind == "OSError" and int(number) == 27 and name == str(path)  # EFBIG, "File too large"
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_first_non_finite_paths():
    assert first_non_finite({"a": [1.0, {"b": 2}], "c": None, "d": "nan"}) is None
    assert first_non_finite({"a": [1.0, {"b": float("nan")}]})[0] == "a[1].b"
    key, value = first_non_finite({"s": {"09": {"ate": np.float64(np.inf)}}})
    assert key == "s.09.ate" and value == np.inf
    assert first_non_finite({"x": np.array([[0.0, -np.inf]])})[0] == "x[0][1]"


def test_json_refuses_nan_with_one_line_and_writes_nothing(tmp_path):
    obj = {"sequences": {"09": {"ate": float("nan"), "t_err": 1.0}}}
    with pytest.raises(ValueError) as info:
        atomic_write_json(tmp_path / "m.json", obj, allow_nan=False)
    assert str(info.value) == f"cannot write {tmp_path / 'm.json'}: non-finite value nan at sequences.09.ate"
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="at sequences.09.ate"):
        check_finite_json(obj, "m.json")
    atomic_write_json(tmp_path / "m.json", {"x": np.float32(0.5), "y": np.arange(2)}, allow_nan=False)
    assert json.loads((tmp_path / "m.json").read_text()) == {"x": 0.5, "y": [0, 1]}
