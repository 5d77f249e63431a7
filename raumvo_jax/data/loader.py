"""Training batches: triplets resized, augmented, with matches, prefetched by threads.

``TripletLoader(sequences, batch_size=12, image_size=(640, 192), samples_per_epoch=2000,
seed=0, augment=True, flip=True, matches=None, max_matches=256, confidence_threshold=0.9,
num_workers=2, prefetch=2, drop_last=True)``; ``for batch in loader.epoch(): ...`` yields the
batches of the current epoch (``len(loader)`` of them) and then moves to the next epoch;
``state_dict()`` / ``load_state_dict()`` resume at the exact next batch (they count batches
handed out, not batches prefetched).

Each batch is a dict of numpy arrays (``docs/INTERFACES.md``, "Training batches"):
``images`` (B, 3, H, W, 3) float32 [0, 1] un-augmented; ``images_aug`` same shape, colour
jittered (identical to ``images`` when ``augment=False``); ``K`` (B, 3, 3) float32 at network
size; ``keypoints_a``, ``keypoints_b`` (B, 2, N, 2) float32 pixels at network size (pair 0 =
(t-1, t), pair 1 = (t, t+1)); ``match_weights`` (B, 2, N) float32 (1 = confidence above the
threshold, 0 = below or padding); ``T_gt`` (B, 2, 4, 4) float32 ``T_a_b`` of both pairs
(identity where unknown) and ``has_gt`` (B,) bool; ``index`` (B, 2) int32 (sequence number
in ``sequences``, centre frame t).

Match sources (one per sequence, or None): any object with ``.image_size`` (W, H),
``.stride`` and ``.pair(i) -> Matches`` for frames ``i`` and ``i + stride`` of the folder
(``raumvo_jax.features`` match cache). Its stride must equal the sequence's stride, so a pair
of consecutive frames of the sequence is the source's pair ``sequence.frame_ids[t]``.

Randomness (flip, jitter) of sample k of epoch e is a pure function of ``(seed, e, k)``:
the batches do not depend on the number of worker threads or on timing.
"""

from __future__ import annotations

import collections
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from raumvo_jax.data.augment import apply_color_jitter, flip_triplet, sample_color_jitter
from raumvo_jax.data.augment import _jitter_one as jitter_in_place
from raumvo_jax.data.sampler import TripletSampler
from raumvo_jax.data.sequence import DataError, Sequence
from raumvo_jax.geometry import camera

__all__ = ["TripletLoader", "prepare_matches", "resize_image"]


def resize_image(image: np.ndarray, size) -> np.ndarray:
    """Resize (H, W, C) to ``size = (W', H')``: area averaging when shrinking, else bilinear.

    Both use the pixel-centre convention of ``geometry.camera.resize_intrinsics``.
    """
    W, H = int(size[0]), int(size[1])
    if image.shape[1] == W and image.shape[0] == H:
        return image
    shrink = W <= image.shape[1] and H <= image.shape[0]
    return cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def prepare_matches(matches, source_size, target_size, max_matches: int, threshold: float):
    """Pad / trim Matches to ``max_matches`` and rescale them to ``target_size``.

    Returns ``(keypoints_a (N, 2), keypoints_b (N, 2), weights (N,), count)`` float32, the
    most confident matches first; ``weights`` is 1 where confidence > ``threshold``. Rescaling
    uses ``u' = (u + 0.5) W'/W - 0.5`` (pixel centres at integers).
    """
    ka = np.asarray(matches.keypoints_a, np.float32).reshape(-1, 2)
    kb = np.asarray(matches.keypoints_b, np.float32).reshape(-1, 2)
    conf = np.asarray(matches.confidence, np.float32).reshape(-1)
    if not (len(ka) == len(kb) == len(conf)):
        raise DataError(f"matches: {len(ka)} keypoints_a, {len(kb)} keypoints_b, {len(conf)} confidences")
    order = np.argsort(-conf, kind="stable")[:max_matches]
    ka, kb, conf = ka[order], kb[order], conf[order]
    sx = np.float32(target_size[0] / source_size[0])
    sy = np.float32(target_size[1] / source_size[1])
    scale = np.array([sx, sy], np.float32)
    ka = (ka + np.float32(0.5)) * scale - np.float32(0.5)
    kb = (kb + np.float32(0.5)) * scale - np.float32(0.5)
    n = len(conf)
    out_a = np.zeros((max_matches, 2), np.float32)
    out_b = np.zeros((max_matches, 2), np.float32)
    w = np.zeros((max_matches,), np.float32)
    out_a[:n], out_b[:n] = ka, kb
    w[:n] = (conf > threshold).astype(np.float32)
    return out_a, out_b, w, n


class _Batch:
    __slots__ = ("epoch", "end", "arrays", "futures")

    def __init__(self, epoch, end, arrays, futures):
        self.epoch, self.end, self.arrays, self.futures = epoch, end, arrays, futures


class TripletLoader:
    """Batches of triplets for training; see the module docstring."""

    def __init__(self, sequences: list[Sequence], batch_size: int = 12, image_size=(640, 192),
                 samples_per_epoch: int = 2000, seed: int = 0, augment: bool = True, flip: bool = True,
                 matches=None, max_matches: int = 256, confidence_threshold: float = 0.9, num_workers: int = 2,
                 prefetch: int = 2, drop_last: bool = True):
        sequences = list(sequences)
        if not sequences:
            raise DataError("loader: no sequences given")
        if not (len(image_size) == 2 and all(isinstance(v, (int, np.integer)) and v > 0 for v in image_size)):
            raise DataError(f"loader: image_size must be two positive integers (W, H), got {image_size!r}")
        if batch_size < 1:
            raise DataError(f"loader: batch_size must be >= 1, got {batch_size}")
        if num_workers < 0 or prefetch < 1 or max_matches < 1:
            raise DataError(f"loader: need num_workers >= 0, prefetch >= 1, max_matches >= 1 (got {num_workers}, "
                            f"{prefetch}, {max_matches})")
        for s in sequences:
            if s.num_frames < 3:
                raise DataError(f"loader: sequence {s.name} has {s.num_frames} frame(s), a triplet needs 3")
        if matches is None:
            matches = [None] * len(sequences)
        matches = list(matches)
        if len(matches) != len(sequences):
            raise DataError(f"loader: {len(matches)} match sources for {len(sequences)} sequences")
        for s, m in zip(sequences, matches):
            if m is None:
                continue
            for attr in ("image_size", "stride", "pair"):
                if not hasattr(m, attr):
                    raise DataError(f"loader: match source of sequence {s.name} has no '{attr}'")
            if int(m.stride) != s.stride:
                raise DataError(f"loader: match source of sequence {s.name} has stride {m.stride}, "
                                f"the sequence stride {s.stride}")
            msize = tuple(int(v) for v in m.image_size)
            # the same frames resized (KITTI's 1241x376 to the network's 640x192 is a 1 % change of
            # aspect), not another camera or crop: a relative bound
            if abs((msize[0] / msize[1]) / (s.image_size[0] / s.image_size[1]) - 1.0) > 0.02:
                raise DataError(f"loader: match source of sequence {s.name} is for images of {msize[0]}x{msize[1]}, "
                                f"the sequence has {s.image_size[0]}x{s.image_size[1]}")
        self.sequences = sequences
        self.matches = matches
        self.batch_size = int(batch_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.augment = bool(augment)
        self.flip = bool(flip)
        self.max_matches = int(max_matches)
        self.threshold = float(confidence_threshold)
        self.drop_last = bool(drop_last)
        self.num_workers = int(num_workers)
        self.prefetch = int(prefetch)
        self.seed = int(seed)
        self.sampler = TripletSampler([s.num_frames for s in sequences], samples_per_epoch, seed)
        self.sampler.batches_per_epoch(self.batch_size, self.drop_last)
        if self.drop_last and self.batch_size > samples_per_epoch:
            raise DataError(f"loader: batch_size {batch_size} exceeds samples_per_epoch {samples_per_epoch}")
        self._K = [np.asarray(camera.resize_intrinsics(s.K, s.image_size, self.image_size), np.float32)
                   for s in sequences]
        self._consumed = (self.sampler.epoch, self.sampler.position)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ state
    def __len__(self) -> int:
        return self.sampler.batches_per_epoch(self.batch_size, self.drop_last)

    @property
    def epoch_index(self) -> int:
        """Epoch of the next batch."""
        epoch, pos = self._consumed
        left = self.sampler.samples_per_epoch - pos
        return epoch + 1 if left == 0 or (self.drop_last and left < self.batch_size) else epoch

    def state_dict(self) -> dict:
        """Resumable state (JSON-serialisable): the sampler at the next batch not yet handed out."""
        state = self.sampler.state_dict()
        state["epoch"], state["position"] = self._consumed
        return {"sampler": state, "batch_size": self.batch_size, "image_size": list(self.image_size)}

    def load_state_dict(self, state: dict) -> None:
        try:
            sampler_state = state["sampler"]
        except (KeyError, TypeError):
            raise DataError("loader state: no 'sampler' entry") from None
        self.sampler.load_state_dict(sampler_state)
        self._consumed = (self.sampler.epoch, self.sampler.position)

    # ------------------------------------------------------------------ samples
    def _sample_rng(self, epoch: int, position: int) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, epoch, position, 0xA06])))

    def load_sample(self, seq_index: int, t: int, rng: np.random.Generator | None = None) -> dict:
        """One triplet centred on frame t of sequence ``seq_index`` as a dict of unbatched arrays."""
        return self._load(seq_index, t, rng)

    def _load(self, seq_index: int, t: int, rng: np.random.Generator | None = None, images=None, images_aug=None) -> dict:
        """:meth:`load_sample`, writing the two image stacks into ``images`` / ``images_aug``
        ((3, H, W, 3) float32, e.g. slots of a batch) when given, so they are not copied again."""
        seq = self.sequences[seq_index]
        W, H = self.image_size
        frames = np.empty((3, H, W, 3), np.uint8)
        for k, i in enumerate((t - 1, t, t + 1)):
            frames[k] = resize_image(seq.image(i), (W, H))
        K = self._K[seq_index].astype(np.float64)
        N = self.max_matches
        ka = np.zeros((2, N, 2), np.float32)
        kb = np.zeros((2, N, 2), np.float32)
        w = np.zeros((2, N), np.float32)
        counts = [0, 0]
        source = self.matches[seq_index]
        if source is not None:
            msize = tuple(int(v) for v in source.image_size)
            for p, a in enumerate((t - 1, t)):
                m = source.pair(int(seq.frame_ids[a]))
                ka[p], kb[p], w[p], counts[p] = prepare_matches(m, msize, (W, H), N, self.threshold)
        if seq.poses is not None:
            T = np.stack([seq.relative_pose(t - 1, t), seq.relative_pose(t, t + 1)])
            has_gt = True
        else:
            T = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()
            has_gt = False
        do_flip = False
        if rng is not None and self.flip:
            do_flip = bool(rng.uniform() < 0.5)
        if do_flip:
            frames, K, _, T = flip_triplet(frames, K, (), T)  # on uint8: cheaper than on float32
            for p in range(2):
                n = counts[p]
                ka[p, :n, 0] = (W - 1) - ka[p, :n, 0]
                kb[p, :n, 0] = (W - 1) - kb[p, :n, 0]
        if images is None:
            images = np.empty((3, H, W, 3), np.float32)
        np.multiply(frames, np.float32(1.0 / 255.0), out=images)  # one pass (flip included)
        if rng is not None and self.augment:
            jitter = sample_color_jitter(rng)
            if images_aug is None:
                images_aug = apply_color_jitter(images, jitter)
            else:
                np.copyto(images_aug, images)
                for k in range(3):
                    jitter_in_place(images_aug[k], jitter)
        elif images_aug is None:
            images_aug = images
        else:
            np.copyto(images_aug, images)
        return {"images": images, "images_aug": images_aug, "K": K.astype(np.float32), "keypoints_a": ka,
                "keypoints_b": kb, "match_weights": w, "T_gt": T.astype(np.float32), "has_gt": np.bool_(has_gt),
                "index": np.array([seq_index, t], np.int32)}

    def _empty_batch(self, b: int) -> dict:
        W, H = self.image_size
        N = self.max_matches
        return {"images": np.empty((b, 3, H, W, 3), np.float32), "images_aug": np.empty((b, 3, H, W, 3), np.float32),
                "K": np.empty((b, 3, 3), np.float32), "keypoints_a": np.empty((b, 2, N, 2), np.float32),
                "keypoints_b": np.empty((b, 2, N, 2), np.float32), "match_weights": np.empty((b, 2, N), np.float32),
                "T_gt": np.empty((b, 2, 4, 4), np.float32), "has_gt": np.empty((b,), bool),
                "index": np.empty((b, 2), np.int32)}

    def _fill(self, arrays: dict, slot: int, seq_index: int, t: int, epoch: int, position: int) -> None:
        try:
            sample = self._load(seq_index, t, self._sample_rng(epoch, position), arrays["images"][slot],
                                arrays["images_aug"][slot])
        except DataError as exc:
            raise DataError(str(exc)) from None
        except Exception as exc:  # anything else: one line naming the sample, no worker traceback
            seq = self.sequences[seq_index]
            raise DataError(f"loader: sequence {seq.name} frame {t}: {type(exc).__name__}: {exc}") from None
        for k, v in sample.items():
            if k not in ("images", "images_aug"):  # written in place
                arrays[k][slot] = v

    def _schedule(self, epoch_limit: int):
        """Queue the next batch of epoch ``epoch_limit``, or return None when it is used up."""
        s = self.sampler
        left = s.samples_per_epoch - s.position
        if s.epoch == epoch_limit and (left == 0 or (self.drop_last and left < self.batch_size)):
            return None
        epoch, start, rows = s.next_batch(self.batch_size, self.drop_last)
        if epoch != epoch_limit:
            raise AssertionError("loader: scheduled past the epoch")  # guarded above
        arrays = self._empty_batch(len(rows))
        futures = []
        for k, (seq_index, t) in enumerate(rows.tolist()):
            if self._pool is None:
                self._fill(arrays, k, seq_index, t, epoch, start + k)
            else:
                futures.append(self._pool.submit(self._fill, arrays, k, seq_index, t, epoch, start + k))
        return _Batch(epoch, start + len(rows), arrays, futures)

    def epoch(self):
        """Yield the remaining batches of the current epoch (all of them for a fresh epoch)."""
        with self._lock:
            # restart from what was handed out: prefetched batches of an abandoned iteration are redone
            self.sampler.epoch, self.sampler.position = self._consumed
            epoch = self.epoch_index
            if epoch != self.sampler.epoch:
                self.sampler.epoch, self.sampler.position = epoch, 0
            if self.num_workers > 0 and self._pool is None:
                self._pool = ThreadPoolExecutor(self.num_workers, thread_name_prefix="raumvo-loader")
        pending: collections.deque[_Batch] = collections.deque()
        try:
            while True:
                while len(pending) < self.prefetch:
                    b = self._schedule(epoch)
                    if b is None:
                        break
                    pending.append(b)
                if not pending:
                    return
                b = pending.popleft()
                for fut in b.futures:
                    exc = fut.exception()
                    if exc is not None:
                        raise DataError(str(exc)) from None
                self._consumed = (b.epoch, b.end)
                yield b.arrays
        finally:
            for b in pending:
                for fut in b.futures:
                    fut.cancel()
            for b in pending:
                for fut in b.futures:
                    if not fut.cancelled():
                        try:
                            fut.result()
                        except Exception:  # noqa: BLE001 - abandoned prefetch; its error does not matter
                            pass

    __iter__ = epoch

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
