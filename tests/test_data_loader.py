"""Sampler, augmentation and the batch loader (docs/INTERFACES.md, "Training batches")."""

import colorsys
import os

import cv2
import numpy as np
import pytest

from raumvo_jax.data import (
    ColorJitter,
    DataError,
    TripletLoader,
    TripletSampler,
    apply_color_jitter,
    open_image_folder,
    open_kitti_sequence,
    prepare_matches,
)
from raumvo_jax.features import Matches
from raumvo_jax.geometry import camera

from test_data_readers import make_kitti


class FakeMatches:
    """A match source as the feature cache: pair(i) = frames (i, i + stride) at image_size."""

    def __init__(self, image_size, stride=1, n=7):
        self.image_size = image_size
        self.stride = stride
        self.n = n
        self.calls = []

    def pair(self, i):
        self.calls.append(i)
        k = np.arange(self.n, dtype=np.float32)
        ka = np.stack([k * 3 + i, k + 1], axis=1)
        kb = ka + np.float32(0.5)
        conf = np.linspace(0.5, 1.0, self.n).astype(np.float32)[::-1].copy()
        conf = np.roll(conf, 2)  # not sorted: the loader must order by confidence
        return Matches(ka, kb, conf)


@pytest.fixture
def root(tmp_path):
    make_kitti(str(tmp_path), "00", n=8, size=(48, 16))
    make_kitti(str(tmp_path), "01", n=5, size=(48, 16))
    return str(tmp_path)


def seqs(root, stride=1):
    return [open_kitti_sequence(root, "00", stride=stride), open_kitti_sequence(root, "01", stride=stride)]


def test_sampler_deterministic_uniform_resumable():
    s = TripletSampler([5, 12], samples_per_epoch=6000, seed=3)
    a = s.epoch_samples(0)
    assert a.shape == (6000, 2)
    np.testing.assert_array_equal(a, TripletSampler([5, 12], 6000, seed=3).epoch_samples(0))
    assert not np.array_equal(a, s.epoch_samples(1))
    # centres 1..n-2 of each sequence, every one of the 3 + 10 triplets about equally likely
    assert a[a[:, 0] == 0, 1].min() == 1 and a[a[:, 0] == 0, 1].max() == 3
    assert a[a[:, 0] == 1, 1].min() == 1 and a[a[:, 0] == 1, 1].max() == 10
    counts = np.bincount(np.where(a[:, 0] == 0, a[:, 1] - 1, 3 + a[:, 1] - 1), minlength=13)
    expected = 6000 / 13
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 40  # 12 degrees of freedom: p ~ 1e-4
    # resume mid-epoch
    s = TripletSampler([5, 12], samples_per_epoch=10, seed=1)
    s.next_batch(4)
    state = s.state_dict()
    rest = [s.next_batch(4)[2] for _ in range(3)]
    s2 = TripletSampler([5, 12], samples_per_epoch=10, seed=1)
    s2.load_state_dict(state)
    for r in rest:
        np.testing.assert_array_equal(r, s2.next_batch(4)[2])
    with pytest.raises(DataError, match="frames"):
        TripletSampler([5, 13], samples_per_epoch=10).load_state_dict(state)
    with pytest.raises(DataError, match="triplet needs 3"):
        TripletSampler([2, 5])


def test_batch_dict_matches_interfaces(root):
    loader = TripletLoader(seqs(root), batch_size=3, image_size=(32, 12), samples_per_epoch=7, seed=0,
                           max_matches=16, num_workers=2)
    batches = list(loader.epoch())
    assert len(batches) == len(loader) == 2  # drop_last: 7 // 3
    b = batches[0]
    shapes = {"images": (3, 3, 12, 32, 3), "images_aug": (3, 3, 12, 32, 3), "K": (3, 3, 3),
              "keypoints_a": (3, 2, 16, 2), "keypoints_b": (3, 2, 16, 2), "match_weights": (3, 2, 16),
              "T_gt": (3, 2, 4, 4), "has_gt": (3,), "index": (3, 2)}
    for k, shape in shapes.items():
        assert b[k].shape == shape, k
    for k in ("images", "images_aug", "K", "keypoints_a", "keypoints_b", "match_weights", "T_gt"):
        assert b[k].dtype == np.float32, k
    assert b["has_gt"].dtype == bool and b["index"].dtype == np.int32
    assert b["images"].min() >= 0 and b["images"].max() <= 1
    assert np.all(b["has_gt"]) and np.all(b["match_weights"] == 0)
    # K at network size (resize_intrinsics), possibly mirrored
    K = camera.resize_intrinsics(open_kitti_sequence(root, "00").K, (48, 16), (32, 12))
    for k in range(3):
        cx = b["K"][k, 0, 2]
        assert np.isclose(cx, K[0, 2], atol=1e-4) or np.isclose(cx, 31 - K[0, 2], atol=1e-4)
        np.testing.assert_allclose(b["K"][k, 1], K[1], atol=1e-4)


def test_images_and_gt_follow_the_frames(root):
    loader = TripletLoader(seqs(root), batch_size=4, image_size=(48, 16), samples_per_epoch=8, augment=False,
                           flip=False, num_workers=0)
    s = seqs(root)
    for b in loader.epoch():
        np.testing.assert_array_equal(b["images"], b["images_aug"])
        for k in range(4):
            q, t = b["index"][k]
            for j, f in enumerate((t - 1, t, t + 1)):
                np.testing.assert_allclose(b["images"][k, j], s[q].image(f) / 255.0, atol=1e-6)
            np.testing.assert_allclose(b["T_gt"][k, 0], s[q].relative_pose(t - 1, t), atol=1e-6)
            np.testing.assert_allclose(b["T_gt"][k, 1], s[q].relative_pose(t, t + 1), atol=1e-6)


def test_matches_rescaled_padded_weighted(root):
    src = FakeMatches((96, 32))
    m = src.pair(4)
    ka, kb, w, n = prepare_matches(m, (96, 32), (48, 16), 10, 0.9)
    assert n == 7 and np.all(w[7:] == 0) and np.all(ka[7:] == 0)
    order = np.argsort(-m.confidence, kind="stable")
    np.testing.assert_allclose(ka[:7], (m.keypoints_a[order] + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(kb[:7], (m.keypoints_b[order] + 0.5) * 0.5 - 0.5)
    np.testing.assert_array_equal(w[:7], (m.confidence[order] > 0.9).astype(np.float32))
    ka, _, w, n = prepare_matches(m, (96, 32), (48, 16), 3, 0.9)  # trimmed to the most confident
    assert n == 3
    np.testing.assert_array_equal(w, [1, 1, 0])  # confidences 1.0, 0.917, 0.833 of the seven
    np.testing.assert_allclose(ka, (m.keypoints_a[order[:3]] + 0.5) * 0.5 - 0.5)


def test_loader_matches_and_flip_consistency(root):
    sources = [FakeMatches((96, 32)), FakeMatches((96, 32))]
    loader = TripletLoader(seqs(root), batch_size=4, image_size=(48, 16), samples_per_epoch=32, matches=sources,
                           max_matches=8, augment=False, flip=True, num_workers=2, seed=5)
    plain = TripletLoader(seqs(root), batch_size=4, image_size=(48, 16), samples_per_epoch=32, matches=sources,
                          max_matches=8, augment=False, flip=False, num_workers=0, seed=5)
    flipped_seen = 0
    for b in loader.epoch():
        for k in range(4):
            q, t = (int(v) for v in b["index"][k])
            ref = plain.load_sample(q, t)
            # pair 0 is frames (t-1, t), pair 1 is (t, t+1): the source was asked for t-1 and t
            raw = FakeMatches((96, 32)).pair(t - 1)
            assert np.isclose(ref["keypoints_a"][0][0, 0], (raw.keypoints_a[np.argmax(raw.confidence), 0] + .5) / 2 - .5)
            if np.array_equal(b["images"][k], ref["images"]):
                np.testing.assert_allclose(b["keypoints_a"][k], ref["keypoints_a"])
                continue
            flipped_seen += 1
            np.testing.assert_array_equal(b["images"][k], ref["images"][:, :, ::-1])
            n = int(ref["match_weights"].shape[1])
            for name in ("keypoints_a", "keypoints_b"):
                valid = np.arange(n) < 7
                np.testing.assert_allclose(b[name][k][:, valid, 0], 47 - ref[name][:, valid, 0])
                np.testing.assert_allclose(b[name][k][:, valid, 1], ref[name][:, valid, 1])
            # the bearing of a flipped keypoint with the flipped K is the mirrored bearing
            Kf, K0 = b["K"][k].astype(np.float64), ref["K"].astype(np.float64)
            x_f = (b["keypoints_a"][k][0, :7, 0] - Kf[0, 2]) / Kf[0, 0]
            x_0 = (ref["keypoints_a"][0, :7, 0] - K0[0, 2]) / K0[0, 0]
            np.testing.assert_allclose(x_f, -x_0, atol=1e-5)
            np.testing.assert_allclose(b["T_gt"][k], camera.flip_pose_horizontally(ref["T_gt"].astype(np.float64)),
                                       atol=1e-6)
    assert 0 < flipped_seen < 32


def test_match_source_checks(root):
    with pytest.raises(DataError, match="stride 2, the sequence stride 1"):
        TripletLoader(seqs(root), matches=[FakeMatches((96, 32), stride=2), None], image_size=(48, 16))
    with pytest.raises(DataError, match="images of 96x96"):
        TripletLoader(seqs(root), matches=[FakeMatches((96, 96)), None], image_size=(48, 16))
    # real KITTI: 1241x376 frames matched at the network's 640x192 (aspect 3.30 vs 3.33) are the
    # same frames resized; 2 % off in aspect is not (48x16 is 3.0: 91x30, 1.1 % off, passes; 123x40, 2.5 %, does not)
    TripletLoader(seqs(root), matches=[FakeMatches((91, 30)), None], image_size=(48, 16))
    with pytest.raises(DataError, match="images of 123x40"):
        TripletLoader(seqs(root), matches=[FakeMatches((123, 40)), None], image_size=(48, 16))
    with pytest.raises(DataError, match="1 match sources for 2 sequences"):
        TripletLoader(seqs(root), matches=[None], image_size=(48, 16))
    with pytest.raises(DataError, match="sequence 01 has no 'image_size'"):
        TripletLoader(seqs(root), matches=[FakeMatches((96, 32)), object()], image_size=(48, 16))


def test_deterministic_across_workers_and_resumable(root):
    def run(workers, state=None, n=None):
        loader = TripletLoader(seqs(root), batch_size=2, image_size=(24, 8), samples_per_epoch=6, seed=9,
                               num_workers=workers, prefetch=3)
        if state is not None:
            loader.load_state_dict(state)
        out = []
        for _ in range(2):  # two epochs
            for b in loader.epoch():
                out.append(b)
                if n is not None and len(out) == n:
                    return out, loader.state_dict()
        return out, loader.state_dict()

    a, _ = run(0)
    b, _ = run(2)
    assert len(a) == 6
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    head, state = run(2, n=4)  # stop inside epoch 1
    tail, _ = run(2, state=state)
    for x, y in zip(head + tail, a):
        np.testing.assert_array_equal(x["images_aug"], y["images_aug"])
        np.testing.assert_array_equal(x["index"], y["index"])


def test_worker_error_is_one_line_in_main_thread(root):
    loader = TripletLoader(seqs(root), batch_size=2, image_size=(24, 8), samples_per_epoch=40, num_workers=2)
    # replace every frame by an image of another size after the checks: decoding in a worker fails
    for name in ("00", "01"):
        d = os.path.join(root, "sequences", name, "image_2")
        for f in os.listdir(d):
            cv2.imwrite(os.path.join(d, f), np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(DataError) as info:
        for _ in loader.epoch():
            pass
    msg = str(info.value)
    assert "\n" not in msg and "image is 5x5" in msg and ".png" in msg
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_folder_sequence_without_gt(tmp_path):
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((8, 24, 3), 20 * i, np.uint8))
    s = open_image_folder(str(tmp_path), (20.0, 20.0, 11.5, 3.5))
    b = next(iter(TripletLoader([s], batch_size=2, image_size=(24, 8), samples_per_epoch=2, num_workers=0)))
    assert not b["has_gt"].any()
    np.testing.assert_array_equal(b["T_gt"], np.broadcast_to(np.eye(4, dtype=np.float32), (2, 2, 4, 4)))


def _jitter_reference(img, j):
    """float64 reference of torchvision's ColorJitter semantics, hue via colorsys."""
    out = img.astype(np.float64)
    grey_w = np.array([0.299, 0.587, 0.114])
    for op in j.order:
        if op == 0:
            out = out * j.brightness
        elif op == 1:
            out = j.contrast * out + (1 - j.contrast) * (out @ grey_w).mean()
        elif op == 2:
            out = j.saturation * out + (1 - j.saturation) * (out @ grey_w)[..., None]
        else:
            flat = out.reshape(-1, 3)
            for p in range(len(flat)):
                h, s, v = colorsys.rgb_to_hsv(*flat[p])
                flat[p] = colorsys.hsv_to_rgb((h + j.hue) % 1.0, s, v)
            out = flat.reshape(out.shape)
        out = np.clip(out, 0, 1)
    return out


@pytest.mark.parametrize("order", [(0, 1, 2, 3), (3, 2, 1, 0), (2, 0, 3, 1)])
def test_color_jitter_against_reference(order):
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, (2, 5, 7, 3)).astype(np.float32)
    j = ColorJitter(1.15, 0.85, 1.2, 0.07, order)
    out = apply_color_jitter(img, j)
    assert out.dtype == np.float32 and out.shape == img.shape
    for k in range(2):
        np.testing.assert_allclose(out[k], _jitter_reference(img[k], j), atol=2e-5)
    # identity factors leave the images unchanged
    np.testing.assert_allclose(apply_color_jitter(img, ColorJitter(1.0, 1.0, 1.0, 0.0, order)), img, atol=1e-6)
