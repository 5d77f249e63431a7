"""The ``disk+lightglue`` matcher: registration, missing weights, settings and digests in match
caches, agreement with the PyTorch reference's matches, and quality on the real KITTI-06 pairs.

Tests that need the real weights skip with the fetch command when they are not cached
(``raumvo weights fetch disk+lightglue``); those on real frames also need ``../shared/data``.
"""

import json
import pathlib
import sys

import cv2
import numpy as np
import pytest

from raumvo_jax import cli
from raumvo_jax.features import MATCHER_NAMES, build_match_cache, get_matcher, load_match_cache, match_pair
from raumvo_jax.features import weights
from raumvo_jax.features.quality import match_quality

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
# the six real pairs of ../shared/data are the experiment's that measures them (kitti06_match_quality.py)
from kitti06_match_quality import PAIRS as KITTI06_PAIRS  # noqa: E402
from kitti06_match_quality import load_pair as load_kitti06_pair  # noqa: E402

FIXTURES = pathlib.Path(__file__).parent / "fixtures"
FETCH = "raumvo weights fetch disk+lightglue"


def test_registered_by_name():
    assert "disk+lightglue" in MATCHER_NAMES


def test_missing_weights_name_the_fetch_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RAUMVO_WEIGHTS", str(tmp_path / "empty"))
    with pytest.raises(weights.WeightsMissing, match="raumvo weights fetch disk\\+lightglue"):
        get_matcher("disk+lightglue")
    code = cli.main(["match", "--data", str(tmp_path), "--seqs", "00", "--matcher", "disk+lightglue",
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and FETCH in err and len(err.strip().splitlines()) == 1


def test_bad_settings_and_weight_paths_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.pth: weight file not found"):
        get_matcher("disk+lightglue", disk_weights=tmp_path / "nothere.pth")
    with pytest.raises(ValueError, match="max_keypoints must be >= 1"):
        get_matcher("disk+lightglue", max_keypoints=0)
    with pytest.raises(ValueError, match="filter_threshold must be in"):
        get_matcher("disk+lightglue", filter_threshold=1.5)
    with pytest.raises(ValueError, match="subpixel must be True or False, got 'no'"):
        get_matcher("disk+lightglue", subpixel="no")
    with pytest.raises(ValueError, match=r"width_confidence must be in \(0, 1\) or -1 \(off\), got 1.5"):
        get_matcher("disk+lightglue", width_confidence=1.5)
    with pytest.raises(ValueError, match="bucket must be >= 1, got 0"):
        get_matcher("disk+lightglue", bucket=0)
    with pytest.raises(ValueError, match="conv_backend must be 'xla' or 'onednn', got 'mkl'"):
        get_matcher("disk+lightglue", conv_backend="mkl")


def test_no_subpixel_flag_is_for_disk_lightglue_only(tmp_path, capsys):
    code = cli.main(["match", "--data", str(tmp_path), "--seqs", "00", "--matcher", "sift", "--no-subpixel",
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--no-subpixel applies to disk+lightglue, not sift" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "matches").exists()


# ---------------------------------------------------------------------------------------------
# real weights


def _matcher(**settings):
    try:
        return get_matcher("disk+lightglue", **settings)
    except weights.WeightsMissing as exc:
        pytest.skip(f"disk+lightglue weights not fetched ({FETCH}): {exc}")


@pytest.fixture(scope="module")
def small():
    """A matcher with a small budget: cheap programs for the cache tests."""
    return _matcher(max_keypoints=128)


def test_settings_hold_the_weight_digests(small):
    s = small.settings
    assert s["matcher"] == "disk+lightglue"
    assert s["disk_weights"] == "disk-depth-save.pth:" + weights.weight_digest("disk+lightglue", "disk-depth-save.pth")
    assert s["lightglue_weights"] == "disk_lightglue.pth:" + weights.weight_digest("disk+lightglue",
                                                                                   "disk_lightglue.pth")
    assert {k: s[k] for k in ("max_keypoints", "nms_window", "score_threshold", "filter_threshold", "subpixel")} == {
        "max_keypoints": 128, "nms_window": 5, "score_threshold": 0.0, "filter_threshold": 0.1, "subpixel": True}
    # LightGlue's early stopping and pruning on by default, at the reference's confidences
    assert (s["depth_confidence"], s["width_confidence"], s["bucket"]) == (0.95, 0.99, 128)
    assert "depth_confidence" not in _matcher(max_keypoints=128, depth_confidence=-1, width_confidence=-1).settings
    json.dumps(s)  # stored in every match cache


class ColourFrames:
    """Stands in for the folder reader with colour frames: a camera panning over a real frame."""

    def __init__(self, rgb, frames=3, size=(96, 64), step=4):
        self.crops = [rgb[40:40 + size[1], 300 + step * i:300 + step * i + size[0]] for i in range(frames)]
        self.num_frames = frames

    def rgb(self, i, image_size):
        return cv2.resize(self.crops[i], tuple(image_size), interpolation=cv2.INTER_AREA)

    def gray(self, i, image_size):
        return cv2.cvtColor(self.rgb(i, image_size), cv2.COLOR_RGB2GRAY)


@pytest.fixture
def colour_frames(shared_data):
    a, _, _, _ = load_kitti06_pair(shared_data, KITTI06_PAIRS[2])
    return ColourFrames(a)


@pytest.mark.slow
def test_cache_records_the_settings_and_refuses_others(small, colour_frames, tmp_path):
    size = (96, 64)
    path = build_match_cache(tmp_path, "00", small, image_size=size, out_dir=tmp_path / "m", progress=False,
                             frames=colour_frames)
    cache = load_match_cache(path, expect={"settings": small.settings, "image_size": size})
    assert cache.settings == small.settings and cache.num_pairs == 2
    # the cache detected in colour: its matches are those of the RGB frames, not of grey ones
    want = small.match(small.detect(colour_frames.rgb(0, size)), small.detect(colour_frames.rgb(1, size)))
    got = cache.pair(0)
    assert want.num_matches > 20
    np.testing.assert_array_equal(got.keypoints_a, want.keypoints_a)
    np.testing.assert_array_equal(got.keypoints_b, want.keypoints_b)
    np.testing.assert_allclose(got.confidence, want.confidence, rtol=0, atol=0)
    grey = small.match(small.detect(colour_frames.gray(0, size)), small.detect(colour_frames.gray(1, size)))
    assert grey.num_matches != want.num_matches or not np.array_equal(grey.keypoints_a, want.keypoints_a)
    # other weights (another digest) or other settings: refused, naming the key
    other_weights = dict(small.settings, disk_weights="disk-depth-save.pth:" + "0" * 64)
    with pytest.raises(ValueError, match="disk_weights: cache has"):
        load_match_cache(path, expect={"settings": other_weights})
    other = _matcher(max_keypoints=64)
    with pytest.raises(ValueError, match="max_keypoints: cache has 128, wanted 64"):
        build_match_cache(tmp_path, "00", other, image_size=size, out_dir=tmp_path / "m", progress=False,
                          frames=colour_frames)
    build_match_cache(tmp_path, "00", other, image_size=size, out_dir=tmp_path / "m", progress=False,
                      frames=colour_frames, overwrite=True)
    assert load_match_cache(path).settings["max_keypoints"] == 64


def test_colour_matcher_needs_colour_frames(small, colour_frames, tmp_path):
    class GreyOnly:
        num_frames = 3

        def gray(self, i, image_size):
            return colour_frames.gray(i, image_size)

    with pytest.raises(ValueError, match="detects in colour frames"):
        build_match_cache(tmp_path, "00", small, image_size=(96, 64), out_dir=tmp_path, progress=False,
                          frames=GreyOnly())
    assert not (tmp_path / "00.npz").exists()


def test_blank_image_gives_no_matches(small):
    blank = np.full((64, 96, 3), 120, np.uint8)
    assert small.detect(blank).num_keypoints == 0
    assert match_pair(blank, blank, small).num_matches == 0


@pytest.mark.slow
def test_matches_are_the_references_on_kitti06(shared_data):
    """End to end against the PyTorch pipeline: frames 12 and 13 at 640x192, 512 keypoints; the
    fixture holds the reference's DISK keypoints and LightGlue matches (how it was made:
    docs/notes/issue-15-lightglue.md). The same coordinate pairs on >= 99 % of its matches, with
    ``subpixel=False`` (the reference's integer keypoints), and early stopping and pruning off, as the
    fixture's reference run (tests/test_features_lightglue_adaptive.py checks them on)."""
    m = _matcher(max_keypoints=512, subpixel=False, depth_confidence=-1, width_confidence=-1)
    a, b, _, _ = load_kitti06_pair(shared_data, KITTI06_PAIRS[2], (640, 192))
    ours = m.match(m.detect(a), m.detect(b))
    with np.load(FIXTURES / "lightglue_kitti06_12-13.npz") as fx:
        ka, kb, m0, s0 = fx["keypoints_a"], fx["keypoints_b"], fx["matches0"], fx["matching_scores0"]
    ref = {(*ka[i], *kb[j]): s0[i] for i, j in enumerate(m0) if j >= 0}
    got = {(*p, *q): c for p, q, c in zip(ours.keypoints_a, ours.keypoints_b, ours.confidence)}
    same = set(ref) & set(got)
    assert len(ref) > 300 and len(same) >= 0.99 * max(len(ref), len(got))
    np.testing.assert_allclose([got[k] for k in same], [ref[k] for k in same], rtol=0, atol=1e-3)


# ---------------------------------------------------------------------------------------------
# quality on the real pairs (issue 15 item 4), default settings (sub-pixel keypoints), at the frames'
# native 1226x370 and at 640x192 (the ports' fixtures)

NATIVE, SMALL = None, (640, 192)


@pytest.fixture(scope="module", params=[NATIVE, SMALL], ids=["native", "640x192"])
def quality(request):
    from conftest import SHARED_DATA

    if not SHARED_DATA.is_dir():
        pytest.skip(f"real reference data not found at {SHARED_DATA} (set RAUMVO_SHARED_DATA)")
    m = _matcher()
    features, out = {}, {}
    for pair in KITTI06_PAIRS:
        a, b, T_a_b, K = load_kitti06_pair(SHARED_DATA, pair, request.param)
        for name, image in ((pair[1], a), (pair[2], b)):  # each frame detected once
            if name not in features:
                features[name] = m.detect(image)
        out[pair[0]] = match_quality(m.match(features[pair[1]], features[pair[2]]), T_a_b, K)
    return request.param, out


@pytest.mark.slow
def test_quality_confident_matches_fit_the_true_geometry(quality):
    _, by_pair = quality
    for label, q in by_pair.items():
        assert q["confident"] >= 200, (label, q)
        assert q["inlier_fraction"] >= (0.90 if label.startswith("13-17") else 0.95), (label, q)


@pytest.mark.slow
def test_quality_plain_f2f_rotation_within_005_deg(quality, request):
    size, by_pair = quality
    if size == SMALL:
        request.applymarker(pytest.mark.xfail(
            strict=True, reason="at 640x192 plain F2F is 0.027-0.071 deg on the five temporal pairs even with "
                                "sub-pixel keypoints (0.064-0.092 without; docs/notes/issue-15.md): the 0.05 deg "
                                "target of issue 15 item 4 is met at the native size only"))
    temporal = {label: q for label, q in by_pair.items() if "L/R" not in label}
    assert len(temporal) == 5
    for label, q in temporal.items():
        assert q["f2f_rotation_error_deg"] <= 0.05, (label, q)


@pytest.mark.slow
def test_subpixel_keypoints_lower_the_rotation_error_on_kitti06(shared_data):
    """The refinement is what brings F2F's rotation down: on pair 13-14 at 640x192 (the worst pair
    with integer keypoints) the sub-pixel keypoints' plain F2F is closer to the truth."""
    a, b, T_a_b, K = load_kitti06_pair(shared_data, KITTI06_PAIRS[3], SMALL)
    errors = {}
    for subpixel in (False, True):
        m = _matcher(subpixel=subpixel)
        errors[subpixel] = match_quality(m.match(m.detect(a), m.detect(b)), T_a_b, K)["f2f_rotation_error_deg"]
    assert errors[True] < 0.8 * errors[False], errors


# ---------------------------------------------------------------------------------------------
# end to end: `raumvo match` and the odometry take the matcher by name (issue 15 item 5)


class _WrongNetwork:
    """A pose network that always answers a 2 degree yaw and no translation: F2F (started there) must
    bring the rotations to the truth."""

    image_size = (384, 128)
    predict_depth = None

    def predict_pose(self, images_a, images_b):
        vectors = np.zeros((images_a.shape[0], 6), np.float32)
        vectors[:, 4] = np.deg2rad(2.0)  # (t, omega): omega about the camera's y axis
        return vectors


@pytest.mark.slow
def test_match_cli_and_odometry_with_disk_lightglue(tmp_path, capsys):
    from raumvo_jax import odometry
    from raumvo_jax.data import open_kitti_sequence, synthesize
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.geometry import se3

    matcher = _matcher(max_keypoints=256)
    synthesize(str(tmp_path / "w"), [6], 6, (384, 128), 0, train=[], test=["06"], progress=False)
    code = cli.main(["match", "--data", str(tmp_path / "w"), "--seqs", "06", "--matcher", "disk+lightglue",
                     "--max-keypoints", "256", "--image-size", "384", "128", "--no-progress"])
    assert code == 0 and "06.npz: 5 pairs" in capsys.readouterr().out
    cache = load_match_cache(tmp_path / "w" / "matches" / "06.npz", expect={"settings": matcher.settings})
    seq = open_kitti_sequence(str(tmp_path / "w"), "06")
    truth = se3.rotation(se3.relative_consecutive(np.asarray(seq.poses, np.float64)))
    settings = odometry.OdometrySettings(mode="raumvo", batch_size=4)
    for source in ({"match_cache": cache}, {"matcher": matcher}):
        result = odometry.run_sequence(seq, _WrongNetwork(), settings, progress=False, **source)
        assert list(result.diagnostics.rotation_source) == ["f2f"] * 5, source
        assert np.all(result.diagnostics.matches_used > 100), source
        err = rotation_error_deg(result.T_rel[:, :3, :3], truth)
        assert np.all(err < 0.2), (source, err)  # the network's is about 2 degrees


@pytest.mark.slow
def test_f2f_learned_matches_experiment_scores_rotations(tmp_path):
    """experiments/f2f_learned_matches.py on a 5-frame world (SIFT, the cheap matcher): the JSON row,
    and its scoring gives 0 for the true rotations and the identity's error for none."""
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
    import f2f_learned_matches as exp

    from raumvo_jax.data import open_kitti_sequence
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.geometry import se3

    out = tmp_path / "r.json"
    assert exp.main(["--world", str(tmp_path / "w"), "--out", str(out), "--seqs", "06", "--matchers", "sift",
                     "--frames", "5"]) == 0
    row = json.loads(out.read_text())["sift 06"]
    assert row["pairs"] == 4 and row["confident_per_pair"] > 50
    assert set(row) >= {"plain", "consensus"} and row["plain"]["r_err_deg_per_100m"] is None  # 5 frames: < 100 m
    seq = open_kitti_sequence(str(tmp_path / "w"), "06")
    truth = se3.rotation(se3.relative_consecutive(np.asarray(seq.poses, np.float64)))
    exact = exp.score(seq, truth, np.ones(4, bool))
    assert exact["rpe_rot_deg"] < 1e-4 and exact["pair_error_median_deg"] < 1e-6  # arccos near 1: ~1e-7 rad
    none = exp.score(seq, truth, np.zeros(4, bool))
    np.testing.assert_allclose(none["rpe_rot_deg"], np.mean(rotation_error_deg(np.eye(3), truth)), rtol=1e-6)
