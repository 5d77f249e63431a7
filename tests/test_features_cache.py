"""Match cache: contents, settings checks, resuming after a kill, bad input; the `raumvo match` command."""

import json
import os

import cv2
import numpy as np
import pytest

from raumvo_jax import cli
from raumvo_jax.features import build_match_cache, default_cache_path, get_matcher, load_match_cache, match_pair
from test_features_sift import texture


def make_sequence(root, name="00", frames=5, size=(128, 96), blank=()):
    """KITTI layout with colour frames panning across one texture by 3 px a frame."""
    folder = root / "sequences" / name / "image_2"
    folder.mkdir(parents=True)
    p = "500 0 64 0 0 500 48 0 0 0 1 0"
    (folder.parent / "calib.txt").write_text("".join(f"P{i}: {p}\n" for i in range(4)))
    big = texture(size[1] + 10, size[0] + 3 * frames + 10)
    images = []
    for i in range(frames):
        gray = big[5:5 + size[1], 3 * i:3 * i + size[0]]
        if i in blank:
            gray = np.zeros_like(gray)
        rgb = np.repeat(gray[:, :, None], 3, axis=2)
        cv2.imwrite(str(folder / f"{i:06d}.png"), rgb)
        images.append(gray)
    return images


class CountingFrames:
    """Stands in for the folder reader; counts reads and can die after some of them."""

    def __init__(self, images, die_after=None):
        self.images = images
        self.num_frames = len(images)
        self.reads = 0
        self.die_after = die_after

    def gray(self, i, image_size):
        if self.die_after is not None and self.reads >= self.die_after:
            raise KeyboardInterrupt
        self.reads += 1
        return cv2.resize(self.images[i], tuple(image_size), interpolation=cv2.INTER_AREA)


SIFT = dict(max_keypoints=300)


def test_cache_holds_the_matches_of_consecutive_pairs(tmp_path):
    images = make_sequence(tmp_path, frames=5)
    matcher = get_matcher("sift", **SIFT)
    path = build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), stride=2, progress=False)
    assert path == default_cache_path(tmp_path, "00") == tmp_path / "matches" / "00.npz"
    assert not (tmp_path / "matches" / ".partial").exists()
    cache = load_match_cache(path, expect={"matcher": "sift", "image_size": (64, 48), "stride": 2})
    assert cache.num_pairs == 3 and cache.stride == 2 and cache.image_size == (64, 48) and cache.num_frames == 5
    assert cache.settings == matcher.settings and cache.sequence == "00"
    for i in range(3):
        a = cv2.resize(images[i], (64, 48), interpolation=cv2.INTER_AREA)
        b = cv2.resize(images[i + 2], (64, 48), interpolation=cv2.INTER_AREA)
        want = match_pair(a, b, matcher)
        got = cache.pair(i)
        assert got.num_matches == want.num_matches > 0
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
            assert g.dtype == np.float32
    assert cache.keypoints_a.shape == (3, int(cache.counts.max()), 2)
    with pytest.raises(IndexError, match="pair 3 out of range"):
        cache.pair(3)


def test_other_settings_are_refused(tmp_path):
    make_sequence(tmp_path, frames=3)
    path = build_match_cache(tmp_path, "00", get_matcher("sift", **SIFT), image_size=(64, 48), progress=False)
    with pytest.raises(ValueError, match=r"matcher: cache has 'sift', wanted 'orb'"):
        load_match_cache(path, expect={"matcher": "orb"})
    with pytest.raises(ValueError, match=r"image_size: cache has \[64, 48\], wanted \[640, 192\]"):
        load_match_cache(path, expect={"image_size": [640, 192]})
    with pytest.raises(ValueError, match=r"max_keypoints: cache has 300, wanted 2000"):
        load_match_cache(path, expect={"settings": get_matcher("sift").settings})
    # building with another matcher or size refuses to reuse or clobber the file
    with pytest.raises(ValueError, match="exists and was made with other settings.*matcher: cache has 'sift'"):
        build_match_cache(tmp_path, "00", get_matcher("orb"), image_size=(64, 48), progress=False)
    with pytest.raises(ValueError, match="image_size"):
        build_match_cache(tmp_path, "00", get_matcher("sift", **SIFT), image_size=(96, 72), progress=False)
    build_match_cache(tmp_path, "00", get_matcher("orb"), image_size=(64, 48), overwrite=True, progress=False)
    assert load_match_cache(path).settings["matcher"] == "orb"


def test_up_to_date_cache_is_not_recomputed(tmp_path):
    images = make_sequence(tmp_path, frames=3)
    matcher = get_matcher("sift", **SIFT)
    path = build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), progress=False)
    before = os.stat(path).st_mtime_ns
    frames = CountingFrames(images)
    build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), progress=False, frames=frames)
    assert frames.reads == 0 and os.stat(path).st_mtime_ns == before


def test_resumes_after_a_kill(tmp_path):
    images = make_sequence(tmp_path, frames=7, blank=(3,))
    matcher = get_matcher("sift", **SIFT)
    reference = load_match_cache(build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), chunk_pairs=2,
                                                   out_dir=tmp_path / "ref", progress=False))
    assert reference.counts[2] == 0 and reference.counts[3] == 0  # blank frame 3: empty pairs flow on
    dying = CountingFrames(images, die_after=5)  # frames 0..4 read: pairs 0-1 and 2-3 saved, pair 4 lost
    with pytest.raises(KeyboardInterrupt):
        build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), chunk_pairs=2, progress=False, frames=dying)
    out = tmp_path / "matches"
    assert not (out / "00.npz").exists()
    chunks = sorted(p.name for p in (out / ".partial").rglob("*.npz"))
    assert chunks == ["pairs_0000000_0000002.npz", "pairs_0000002_0000004.npz"]
    resumed = CountingFrames(images)
    path = build_match_cache(tmp_path, "00", matcher, image_size=(64, 48), chunk_pairs=2, progress=False,
                             frames=resumed)
    assert resumed.reads == 3  # frames 4, 5, 6 only
    cache = load_match_cache(path)
    np.testing.assert_array_equal(cache.counts, reference.counts)
    for name in ("keypoints_a", "keypoints_b", "confidence"):
        np.testing.assert_array_equal(getattr(cache, name), getattr(reference, name))
    assert not (out / ".partial").exists()


def test_chunks_of_other_settings_are_not_mixed_in(tmp_path):
    images = make_sequence(tmp_path, frames=5)
    with pytest.raises(KeyboardInterrupt):
        build_match_cache(tmp_path, "00", get_matcher("orb"), image_size=(64, 48), chunk_pairs=1, progress=False,
                          frames=CountingFrames(images, die_after=3))
    frames = CountingFrames(images)
    path = build_match_cache(tmp_path, "00", get_matcher("sift", **SIFT), image_size=(64, 48), chunk_pairs=1,
                             progress=False, frames=frames)
    assert frames.reads == 5 and load_match_cache(path).settings["matcher"] == "sift"


def test_bad_sequences_and_files(tmp_path):
    matcher = get_matcher("sift", **SIFT)
    with pytest.raises(FileNotFoundError, match=r"sequence folder not found: .*sequences[/\\]07"):
        build_match_cache(tmp_path, "07", matcher, progress=False)
    (tmp_path / "sequences" / "08" / "image_2").mkdir(parents=True)
    (tmp_path / "sequences" / "08" / "calib.txt").write_text("P2: 500 0 64 0 0 500 48 0 0 0 1 0\n")
    with pytest.raises(ValueError, match=r"sequences[/\\]08[/\\]image_2: no images"):
        build_match_cache(tmp_path, "08", matcher, progress=False)
    make_sequence(tmp_path, name="09", frames=2)
    with pytest.raises(ValueError, match="2 frames give no pair at stride 2"):
        build_match_cache(tmp_path, "09", matcher, stride=2, progress=False)
    with pytest.raises(FileNotFoundError, match="match cache not found"):
        load_match_cache(tmp_path / "nothing.npz")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="broken.npz: unreadable match cache"):
        load_match_cache(broken)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, keypoints_a=np.zeros((1, 1, 2)))
    with pytest.raises(ValueError, match="not a match cache .missing meta, keypoints_b"):
        load_match_cache(foreign)
    other = tmp_path / "other.npz"
    meta = {"format": "something-else", "version": 1}
    np.savez(other, meta=np.array(json.dumps(meta)), keypoints_a=np.zeros((1, 1, 2)), keypoints_b=np.zeros((1, 1, 2)),
             confidence=np.zeros((1, 1)), counts=np.zeros(1, np.int32))
    with pytest.raises(ValueError, match="not a raumvo match cache"):
        load_match_cache(other)


def test_cli_builds_caches_and_reports_errors(tmp_path, capsys):
    make_sequence(tmp_path, name="00", frames=3)
    make_sequence(tmp_path, name="01", frames=3)
    code = cli.main(["match", "--data", str(tmp_path), "--seqs", "00", "01", "--matcher", "orb",
                     "--image-size", "64", "48", "--max-keypoints", "200", "--out", str(tmp_path / "matches" / "c"),
                     "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "00.npz: 2 pairs" in out and "01.npz: 2 pairs" in out
    assert load_match_cache(tmp_path / "matches" / "c" / "01.npz").settings["max_keypoints"] == 200
    code = cli.main(["match", "--data", str(tmp_path), "--seqs", "05", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "sequence folder not found" in err and len(err.strip().splitlines()) == 1
    code = cli.main(["match", "--data", str(tmp_path), "--seqs", "00", "--image-size", "64", "48",
                     "--out", str(tmp_path / "matches" / "c"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "made with other settings" in err
