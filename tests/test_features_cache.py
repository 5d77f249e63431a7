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


# ----------------------------------------------------------------------------- what a cache was made from


def _tree(root) -> dict:
    from test_paths import tree_digest

    return tree_digest(root)


def _cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _rerender(root, name="00", frames=5):
    """The same sequence rendered anew with other content (a ``raumvo synth --overwrite``)."""
    import shutil

    shutil.rmtree(root / "sequences" / name)
    images = make_sequence(root, name=name, frames=frames)
    for i in range(frames):
        path = root / "sequences" / name / "image_2" / f"{i:06d}.png"
        cv2.imwrite(str(path), np.repeat(255 - images[i][:, :, None], 3, axis=2))


def test_stale_cache_is_rebuilt_by_match_and_refused_by_odometry_and_train(tmp_path, capsys):
    from raumvo_jax.data import open_kitti_sequence

    make_sequence(tmp_path, frames=5)
    match = ["match", "--data", tmp_path, "--seqs", "00", "--image-size", 64, 48, "--no-progress"]
    assert _cli(capsys, *match)[0] == 0
    path = tmp_path / "matches" / "00.npz"
    old = load_match_cache(path, sequence=open_kitti_sequence(tmp_path, "00"))  # fresh: accepted
    _rerender(tmp_path)
    seq = open_kitti_sequence(tmp_path, "00")
    rebuild = f"rebuild it with `raumvo match --data {tmp_path} --seqs 00 --matcher sift --image-size 64 48"
    with pytest.raises(ValueError, match=rf"^{path}: stale match cache of sequence 00: .*; {rebuild}"):
        load_match_cache(path, sequence=seq)
    # odometry and train refuse it in one line, before anything is written (no checkpoint needed to see it)
    before = _tree(tmp_path)
    code, _, err = _cli(capsys, "odometry", "--checkpoint", tmp_path / "R", "--data", tmp_path, "--seqs", "00",
                        "--out", tmp_path.parent / "odo", "--no-progress")
    assert code == 2 and len(err) == 1 and f"{path}: stale match cache of sequence 00" in err[0], err
    assert rebuild in err[0] and not (tmp_path.parent / "odo").exists()
    code, _, err = _cli(capsys, "train", "--config", "smoke", "--data", tmp_path, "--workdir", tmp_path.parent / "run",
                        "--no-progress", "--config.data.train_sequences=['00']", "--config.eval.sequences=['00']")
    assert code == 2 and len(err) == 1 and f"{path}: stale match cache of sequence 00" in err[0], err
    assert not (tmp_path.parent / "run").exists() and _tree(tmp_path) == before
    # match rebuilds it (no --overwrite needed: same settings, other images), saying why
    code, out, err = _cli(capsys, *match)
    assert code == 0 and len(err) == 1 and err[0].startswith(f"raumvo match: {path}: stale ("), err
    assert err[0].endswith("; rebuilding")
    new = load_match_cache(path, sequence=seq)
    assert new.meta["inputs"] != old.meta["inputs"]
    assert _cli(capsys, *match)[2] == []  # now up to date: left as it is, nothing said


def test_digest_survives_a_copy_and_sees_sizes_counts_and_sampled_content(tmp_path):
    import shutil

    from raumvo_jax.data import open_kitti_sequence

    make_sequence(tmp_path / "a", frames=5)
    build_match_cache(tmp_path / "a", "00", get_matcher("sift", **SIFT), image_size=(64, 48), progress=False)
    # a copy (new modification times, as cp or git clone give) is the same input
    shutil.copytree(tmp_path / "a", tmp_path / "b", copy_function=shutil.copy)
    path = tmp_path / "b" / "matches" / "00.npz"
    load_match_cache(path, sequence=open_kitti_sequence(tmp_path / "b", "00"))
    load_match_cache(path, sequence=open_kitti_sequence(tmp_path / "b", "00", stride=2))  # a strided reader
    frame = tmp_path / "b" / "sequences" / "00" / "image_2" / "000002.png"
    data = bytearray(frame.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other content
    frame.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"000002.png is not the image the cache was made from \(another SHA-256\)"):
        load_match_cache(path, sequence=open_kitti_sequence(tmp_path / "b", "00"))
    cv2.imwrite(str(frame), np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"000002.png holds \d+ bytes, the cache was made from one of \d+"):
        load_match_cache(path, sequence=open_kitti_sequence(tmp_path / "b", "00"))
    shutil.copy(frame.parent / "000004.png", frame.parent / "000005.png")
    with pytest.raises(ValueError, match="the folder holds 6 images, the cache was made from 5"):
        load_match_cache(path, sequence=open_kitti_sequence(tmp_path / "b", "00"))


def _rewrite(path, **changes):
    """Rewrite the cache at ``path`` with arrays or meta entries changed (``meta={...}`` merged)."""
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"]))
    meta.update(changes.pop("meta", {}))
    for key in changes.pop("drop_meta", ()):
        meta.pop(key)
    arrays.update(changes, meta=np.array(json.dumps(meta)))
    np.savez(path, **arrays)


def test_a_cache_of_format_version_1_is_refused_and_rebuilt(tmp_path, capsys):
    make_sequence(tmp_path, frames=3)
    match = ["match", "--data", tmp_path, "--seqs", "00", "--image-size", 64, 48, "--no-progress"]
    assert _cli(capsys, *match)[0] == 0
    path = tmp_path / "matches" / "00.npz"
    _rewrite(path, meta={"version": 1}, drop_meta=["inputs"])
    with pytest.raises(ValueError, match=rf"^{path}: match cache of format version 1, which records no digest of its "
                                         rf"images .*; rebuild it with `raumvo match --data ROOT --seqs 00 "):
        load_match_cache(path)
    from raumvo_jax.data import open_kitti_sequence

    with pytest.raises(ValueError, match=rf"format version 1, .*`raumvo match --data {tmp_path} --seqs 00 .*`$"):
        load_match_cache(path, sequence=open_kitti_sequence(tmp_path, "00"))  # as training and odometry load it
    code, _, err = _cli(capsys, *match)
    assert code == 0 and len(err) == 1 and "made by format version 1" in err[0] and "rebuilding" in err[0], err
    assert load_match_cache(path).meta["version"] == 2


@pytest.mark.parametrize("case", ["nan", "outside", "negative", "confidence", "counts"])
def test_loading_checks_values_and_names_the_first_bad_entry(tmp_path, capsys, case):
    make_sequence(tmp_path, frames=3)
    path = build_match_cache(tmp_path, "00", get_matcher("sift", **SIFT), image_size=(64, 48), progress=False)
    cache = load_match_cache(path)
    kpa, kpb, conf, counts = cache.keypoints_a.copy(), cache.keypoints_b.copy(), cache.confidence.copy(), cache.counts
    assert counts[1] > 3
    inside = "is not a finite point inside the cache's 64x48 image"
    expected = {"nan": rf"keypoints_a\[1, 3\] = \(nan, [\d.]+\) {inside}",
                "outside": rf"keypoints_b\[1, 3\] = \(5000, [\d.]+\) {inside}",
                "negative": rf"keypoints_a\[1, 3\] = \([\d.]+, -1\) {inside}",
                "confidence": r"confidence\[1, 3\] = 1.5 is not in \[0, 1\]",
                "counts": rf"counts\[1\] = {kpa.shape[1] + 1} is outside \[0, {kpa.shape[1]}\] \(the padded width\)",
                }[case]
    if case == "nan":
        kpa[1, 3, 0] = np.nan
    elif case == "outside":
        kpb[1, 3, 0] = 5000.0
    elif case == "negative":
        kpa[1, 3, 1] = -1.0
    elif case == "confidence":
        conf[1, 3] = 1.5
    else:
        counts = counts.copy()
        counts[1] = kpa.shape[1] + 1
    kpa[0, counts[0]:] = np.nan  # the padding past counts[p] is never looked at
    _rewrite(path, keypoints_a=kpa, keypoints_b=kpb, confidence=conf, counts=counts)
    with pytest.raises(ValueError, match=rf"^{path}: {expected}$"):
        load_match_cache(path)
    # and so does odometry, the command that used to fall back to the pose network on every pair
    code, _, err = _cli(capsys, "odometry", "--checkpoint", tmp_path / "R", "--data", tmp_path, "--seqs", "00",
                        "--out", tmp_path.parent / f"odo-{case}", "--no-progress")
    assert code == 2 and len(err) == 1 and str(path) in err[0], err
