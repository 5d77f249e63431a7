"""Config files and command-line overrides."""

import pathlib

import pytest

from raumvo_jax.train.config import ConfigError, apply_overrides, flatten, load_config

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "configs"


def test_configs_load_and_hold_the_papers_numbers():
    paper = load_config(CONFIGS / "paper.py")
    assert paper["data"]["image_size"] == [640, 192]
    assert paper["optim"] == {"learning_rate": 1e-4, "b1": 0.9, "b2": 0.999, "plateau_patience": 10,
                              "plateau_factor": 0.5}
    assert (paper["loss"]["ssim_weight"], paper["loss"]["smoothness"], paper["loss"]["consistency"],
            paper["loss"]["rotation"]) == (0.85, 1e-3, 0.5, 1.0)
    assert paper["train"]["samples_per_epoch"] == 2000 and paper["train"]["max_epochs"] == 1800
    assert paper["data"]["match_threshold"] == 0.9
    for name in ("cpu_small", "smoke"):
        config = load_config(CONFIGS / f"{name}.py")
        assert config["name"] == name
        assert set(flatten(config)) == set(flatten(paper))  # same keys: overrides work on every config


def test_overrides_parse_values_and_refuse_unknown_keys():
    config = load_config(CONFIGS / "smoke.py")
    out = apply_overrides(config, ["--config.train.batch_size=8", "--config.model.dtype=bfloat16",
                                   "--config.optim.learning_rate=3e-4", "config.data.image_size=[128, 64]",
                                   "f2f.adjoint='unrolled'", "--config.data.matches=None"])
    assert out["train"]["batch_size"] == 8 and out["model"]["dtype"] == "bfloat16"
    assert out["optim"]["learning_rate"] == 3e-4 and out["data"]["image_size"] == [128, 64]
    assert out["f2f"]["adjoint"] == "unrolled" and out["data"]["matches"] is None
    assert config["train"]["batch_size"] == 2  # the input is not modified
    with pytest.raises(ConfigError, match=r"train\.batch_size"):
        apply_overrides(config, ["--config.train.batchsize=8"])
    with pytest.raises(ConfigError, match="holds int"):
        apply_overrides(config, ["--config.train.batch_size=big"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(config, ["--config.train.batch_size"])


def test_bad_config_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.py"):
        load_config(tmp_path / "nothere.py")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="get_config"):
        load_config(tmp_path / "empty.py")


def test_pose_zero_init_zeroes_only_the_last_pose_layer():
    import jax
    import numpy as np

    from raumvo_jax.train.state import create_train_state

    config = load_config(CONFIGS / "smoke.py")
    plain = create_train_state(jax.random.key(0), config)
    config["model"]["pose_zero_init"] = True
    zeroed = create_train_state(jax.random.key(0), config)
    last = zeroed.params["pose"]["decoder"]["pose_2"]
    assert set(last) == {"kernel", "bias"} and all(not np.any(np.asarray(v)) for v in last.values())
    assert np.any(np.asarray(plain.params["pose"]["decoder"]["pose_2"]["kernel"]))
    # everything else is drawn exactly as without the option
    rest = lambda p: [np.asarray(x) for x in jax.tree_util.tree_leaves(  # noqa: E731
        {"depth": p["depth"], "pose": {**p["pose"], "decoder": {k: v for k, v in p["pose"]["decoder"].items()
                                                                 if k != "pose_2"}}})]
    for a, b in zip(rest(zeroed.params), rest(plain.params)):
        np.testing.assert_array_equal(a, b)
