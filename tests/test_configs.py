"""Configs (raumvo_jax.configs): the packaged ones, the schema, overrides, and every bad input as one line."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
from ml_collections import ConfigDict

from raumvo_jax import configs
from raumvo_jax.configs import ConfigError
from raumvo_jax.configs._schema import SCHEMA

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_configs_load_and_hold_the_papers_numbers():
    paper = configs.load("paper")
    assert isinstance(paper, ConfigDict) and paper.is_locked
    assert paper.data.image_size == [640, 192]
    assert paper.optim.to_dict() == {"learning_rate": 1e-4, "b1": 0.9, "b2": 0.999, "plateau_patience": 10,
                                     "plateau_factor": 0.5}
    assert (paper.loss.ssim_weight, paper.loss.smoothness, paper.loss.consistency,
            paper.loss.rotation) == (0.85, 1e-3, 0.5, 1.0)
    assert paper.train.samples_per_epoch == 2000 and paper.train.max_epochs == 1800
    assert paper.data.match_threshold == 0.9
    assert set(configs.flatten(paper)) == set(SCHEMA)  # the schema covers every key, no more
    for name in ("cpu_small", "smoke"):
        config = configs.load(name)
        assert config.name == name
        assert set(configs.flatten(config)) == set(SCHEMA)  # same keys: overrides work on every config
        # experiments/configs/NAME.py (named by the notes) is the packaged config
        assert configs.load(REPO / "experiments" / "configs" / f"{name}.py") == config


def test_overrides_are_parsed_by_the_fields_type():
    config = configs.load("smoke")
    out = configs.apply_overrides(config, [
        "--config.train.batch_size=8", "--config.model.dtype=bfloat16", "--config.optim.learning_rate=3e-4",
        "config.data.image_size=[128, 64]", "f2f.adjoint='unrolled'", "--config.data.matches=None",
        "--config.data.augment=false", "--config.data.train_sequences=00,01", "--config.optim.b1=0",
        "--config.f2f.robust=huber", "--config.eval.sequences=['03']"])
    assert out.train.batch_size == 8 and out.model.dtype == "bfloat16"
    assert out.optim.learning_rate == 3e-4 and out.data.image_size == [128, 64]
    assert out.f2f.adjoint == "unrolled" and out.data.matches is None and out.data.augment is False
    assert out.data.train_sequences == ["00", "01"] and out.eval.sequences == ["03"]
    assert out.optim.b1 == 0.0 and isinstance(out.optim.b1, float)  # an int given for a float field
    assert out.f2f.robust == "huber"
    assert config.train.batch_size == 2  # the input is not modified
    assert configs.load("smoke", ["--config.train.batch_size=8"]).train.batch_size == 8


@pytest.mark.parametrize("override, message", [
    ("--config.train.batch_sise=4", "train.batch_sise: unknown key (did you mean batch_size?)"),
    ("--config.trian.batch_size=4", "trian: unknown section (did you mean train?)"),
    ("--config.train.batch_size=four", "train.batch_size: expected int, got 'four'"),
    ("--config.train.batch_size=2.5", "train.batch_size: expected int, got '2.5'"),
    ("--config.data.augment=maybe", "data.augment: expected bool, got 'maybe'"),
    ("--config.train.batch_size=None", "train.batch_size: expected int, got 'None'"),
    ("--config.train.phase2_mode=later", "train.phase2_mode: must be one of 'epoch', 'plateau', got 'later'"),
    ("--config.f2f.adjoint=backprop", "f2f.adjoint: must be one of 'stop', 'implicit', 'unrolled'"),
    ("--config.f2f.robust=ransac", "f2f.robust: F2F robust mode must be None or one of"),
    ("--config.train.batch_size=-2", "train.batch_size: must be >= 1, got -2"),
    ("--config.eval.depth_frames=0", "eval.depth_frames: must be >= 1, got 0"),
    ("--config.eval.depth_frames=all", "eval.depth_frames: expected int or None, got 'all'"),
    ("--config.data.match_threshold=1.5", "data.match_threshold: must be in [0, 1], got 1.5"),
    ("--config.train.max_skipped_fraction=1", "train.max_skipped_fraction: must be in [0, 1), got 1.0"),
    ("--config.data.image_size=64,32,3", "data.image_size: expected list of 2 int, got 3 entries"),
    ("--config.model.max_depth=0.05", "model.max_depth: must be > model.min_depth 0.1, got 0.05"),
    ("--config.train.batch_size", "must look like --config.key=value"),
    # issue 22: what failed later, naming neither key nor file
    ("--config.data.image_size=[63,31]", "data.image_size: entries must be multiples of 32 (the networks halve the "
                                         "size five times), e.g. [64, 32], got [63, 31]"),
    ("--config.data.image_size=[100000,100000]", "data.image_size: entries must be at most 8192"),
    ("--config.data.image_size=[0,32]", "data.image_size: entries must be > 0"),
    ("--config.f2f.min_matches=64", "f2f.min_matches: must be <= data.max_matches 32, got 64"),
    ("--config.data.min_matched_fraction=1.5", "data.min_matched_fraction: must be in [0, 1], got 1.5"),
])
def test_each_bad_override_is_one_line_naming_the_key_and_the_file(override, message):
    with pytest.raises(ConfigError) as info:
        configs.load("smoke", [override])
    text = str(info.value)
    assert message in text and "\n" not in text
    assert text.startswith("raumvo_jax/configs/smoke.py: ")


def _write(tmp_path, name, body):
    path = tmp_path / name
    path.write_text(body)
    return path


START = "from raumvo_jax.configs import smoke\n\ndef get_config():\n    config = smoke.get_config()\n"


@pytest.mark.parametrize("body, message", [
    (START + "    config.train.batch_sise = 4\n    return config\n",
     "train.batch_sise: unknown key (did you mean batch_size?)"),
    (START + "    config.trian = {'batch_size': 4}\n    return config\n",
     "trian: unknown section (did you mean train?)"),
    (START + "    config.train.phase2_mode = 'later'\n    return config\n", "train.phase2_mode: must be one of"),
    (START + "    config.data.matches = 5\n    return config\n", "data.matches: expected str or None, got int 5"),
    (START + "    del config.train['log_every']\n    return config\n", "train.log_every: missing"),
    (START + "    return config\n  x = (\n", "line 6: syntax error"),
    ("import raumvo_jax.nothere\n", "running the file raised ModuleNotFoundError"),
    (START + "    raise RuntimeError('broken\\nsecond line')\n", "get_config() raised RuntimeError: broken"),
    (START + "    config.train.batch_size = 'four'\n    return config\n", "get_config() raised TypeError"),
    ("x = 1\n", "defines no get_config()"),
    ("def get_config():\n    return [1]\n", "a config must be a dict or ConfigDict, got list"),
    # issue 22: a get_config() that exits ended the command with its status and no word
    (START + "    import sys\n    sys.exit(0)\n", "get_config() called sys.exit(0) instead of returning a config"),
    (START + "    raise SystemExit('no')\n", "get_config() called sys.exit('no') instead of returning a config"),
    ("import sys\nsys.exit(3)\n", "running the file called sys.exit(3) instead of returning a config"),
])
def test_each_bad_config_file_is_one_line_naming_the_file(tmp_path, body, message):
    path = _write(tmp_path, "mine.py", body)
    with pytest.raises(ConfigError) as info:
        configs.load(path)
    text = str(info.value)
    assert message in text and "\n" not in text
    assert text.startswith(os.fspath(path)), text


def test_a_config_file_may_return_a_plain_dict_and_import_its_siblings(tmp_path):
    _write(tmp_path, "base.py", "from raumvo_jax.configs import paper\n\ndef get_config():\n"
                                "    return paper.get_config().to_dict()\n")
    path = _write(tmp_path, "mine.py", "import base\n\ndef get_config():\n    c = base.get_config()\n"
                                       "    c['train']['batch_size'] = 8\n    return c\n")
    config = configs.load(path)
    assert config.train.batch_size == 8 and config.is_locked
    with pytest.raises(AttributeError, match="batch_sise"):  # locked: a typo in a script is refused too
        config.train.batch_sise = 3


def test_unknown_names_and_missing_files():
    with pytest.raises(ConfigError, match=r"'cpu_smal'.*did you mean cpu_small\?"):
        configs.load("cpu_smal")
    with pytest.raises(ConfigError, match="config file not found: .*nothere.py"):
        configs.load("/nonexistent/nothere.py")


def test_run_config_json_round_trips_and_old_runs_get_new_keys(tmp_path):
    config = configs.load("smoke", ["train.batch_size=4"])
    path = tmp_path / "config.json"
    path.write_text(configs.to_json(config))
    assert configs.read_json(path) == config
    old = json.loads(configs.to_json(config))
    del old["train"]["max_skipped_fraction"]  # a run saved before the key existed
    path.write_text(json.dumps(old))
    assert configs.read_json(path).train.max_skipped_fraction == configs.load("paper").train.max_skipped_fraction
    old["train"]["batchsize"] = 4
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match=r"config.json: train.batchsize: unknown key"):
        configs.read_json(path)


@pytest.mark.parametrize("args, message", [
    (["--config.train.batch_sise=4"], "train.batch_sise: unknown key (did you mean batch_size?)"),
    (["--config.trian.batch_size=4"], "trian: unknown section (did you mean train?)"),
    (["--config.train.batch_size=four"], "train.batch_size: expected int, got 'four'"),
])
def test_cli_refuses_a_bad_config_in_one_line_and_writes_nothing(tmp_path, args, message):
    workdir = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "raumvo_jax.cli", "train", "--config", "smoke", "--data",
                             os.fspath(tmp_path), "--workdir", os.fspath(workdir), *args],
                            capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"raumvo train: error: raumvo_jax/configs/smoke.py: {message} "
                                                  f"(override '{args[0]}')"]
    assert not workdir.exists()


def test_cli_refuses_a_config_file_with_a_syntax_error(tmp_path):
    path = _write(tmp_path, "broken.py", "def get_config(:\n")
    result = subprocess.run([sys.executable, "-m", "raumvo_jax.cli", "train", "--config", os.fspath(path), "--data",
                             os.fspath(tmp_path), "--workdir", os.fspath(tmp_path / "run")],
                            capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"raumvo train: error: {path}: line 1: syntax error: invalid syntax"]
    assert not (tmp_path / "run").exists()


def test_cli_reports_a_get_config_that_exits(tmp_path, capsys):
    """``sys.exit(0)`` inside get_config(): exit 2 and one line, not exit 0 and silence (issue 22)."""
    from raumvo_jax import cli

    path = _write(tmp_path, "exits.py", START + "    import sys\n    sys.exit(0)\n")
    code = cli.main(["train", "--config", os.fspath(path), "--data", os.fspath(tmp_path), "--workdir",
                     os.fspath(tmp_path / "run")])
    assert code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"raumvo train: error: {path}: get_config() called sys.exit(0) instead of returning a config"]
    assert not (tmp_path / "run").exists()


def test_pose_zero_init_zeroes_only_the_last_pose_layer():
    import jax
    import numpy as np

    from raumvo_jax.train.state import create_train_state

    config = configs.load("smoke")
    plain = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    zero = configs.load("smoke", ["model.pose_zero_init=true"])
    zeroed = create_train_state(jax.random.key(0), zero.model, zero.optim, zero.data.image_size)
    last = zeroed.params["pose"]["decoder"]["pose_2"]
    assert set(last) == {"kernel", "bias"} and all(not np.any(np.asarray(v)) for v in last.values())
    assert np.any(np.asarray(plain.params["pose"]["decoder"]["pose_2"]["kernel"]))
    # everything else is drawn exactly as without the option
    rest = lambda p: [np.asarray(x) for x in jax.tree_util.tree_leaves(  # noqa: E731
        {"depth": p["depth"], "pose": {**p["pose"], "decoder": {k: v for k, v in p["pose"]["decoder"].items()
                                                                 if k != "pose_2"}}})]
    for a, b in zip(rest(zeroed.params), rest(plain.params)):
        np.testing.assert_array_equal(a, b)
