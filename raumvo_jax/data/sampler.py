"""Triplet sampler: epochs of N triplets (t-1, t, t+1) drawn with replacement, resumable.

Every valid triplet of every sequence (centre frames 1 .. n-2 of a sequence of n frames) is
equally likely (the paper: an epoch is 2000 samples drawn with replacement). The samples of
epoch ``e`` are a pure function of ``(seed, e)``, so the sampler's state is just
``{seed, epoch, position}`` plus a fingerprint of the sequence lengths: ``state_dict()`` goes
into a checkpoint and ``load_state_dict()`` resumes at the exact next sample.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC

import numpy as np

from raumvo_jax.data.sequence import DataError

__all__ = ["TripletSampler"]


class TripletSampler:
    """``TripletSampler(frame_counts, samples_per_epoch=2000, seed=0)``.

    frame_counts: frames of each sequence (after its stride). ``epoch_samples(e)`` ->
    (N, 2) int64 rows ``(sequence index, centre frame t)``; ``next_batch(B)`` -> (B, 2) rows
    from the current position, moving to the next epoch when one is used up (a batch never
    straddles two epochs: the last batch of an epoch may be short unless ``drop_last``).
    """

    def __init__(self, frame_counts: SequenceABC[int], samples_per_epoch: int = 2000, seed: int = 0):
        counts = [int(n) for n in frame_counts]
        if not counts:
            raise DataError("sampler: no sequences given")
        for k, n in enumerate(counts):
            if n < 3:
                raise DataError(f"sampler: sequence {k} has {n} frame(s); a triplet needs 3")
        if samples_per_epoch < 1:
            raise DataError(f"sampler: samples_per_epoch must be >= 1, got {samples_per_epoch}")
        self.frame_counts = tuple(counts)
        self.samples_per_epoch = int(samples_per_epoch)
        self.seed = int(seed)
        self.epoch = 0
        self.position = 0
        triplets = np.array([n - 2 for n in counts], np.int64)
        self._cum = np.concatenate([[0], np.cumsum(triplets)])
        self._cache: tuple[int, np.ndarray] | None = None

    @property
    def num_triplets(self) -> int:
        return int(self._cum[-1])

    def epoch_samples(self, epoch: int) -> np.ndarray:
        """(N, 2) int64 ``(sequence, centre t)`` of epoch ``epoch`` (pure in seed and epoch)."""
        if self._cache is not None and self._cache[0] == epoch:
            return self._cache[1]
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, int(epoch), 0x5A])))
        flat = rng.integers(0, self.num_triplets, self.samples_per_epoch)
        seq = np.searchsorted(self._cum, flat, side="right") - 1
        centre = flat - self._cum[seq] + 1
        out = np.stack([seq, centre], axis=1).astype(np.int64)
        self._cache = (int(epoch), out)
        return out

    def next_batch(self, batch_size: int, drop_last: bool = True) -> tuple[int, int, np.ndarray]:
        """``(epoch, first position, rows (b, 2))`` of the next batch; advances the state."""
        if batch_size < 1:
            raise DataError(f"sampler: batch_size must be >= 1, got {batch_size}")
        if batch_size > self.samples_per_epoch and drop_last:
            raise DataError(f"sampler: batch_size {batch_size} exceeds samples_per_epoch {self.samples_per_epoch}")
        left = self.samples_per_epoch - self.position
        if left == 0 or (drop_last and left < batch_size):
            self.epoch += 1
            self.position = 0
        rows = self.epoch_samples(self.epoch)[self.position:self.position + batch_size]
        out = (self.epoch, self.position, rows)
        self.position += len(rows)
        return out

    def batches_per_epoch(self, batch_size: int, drop_last: bool = True) -> int:
        n = self.samples_per_epoch
        return n // batch_size if drop_last else -(-n // batch_size)

    def state_dict(self) -> dict:
        """JSON-serialisable state: seed, epoch, position and the sequence fingerprint."""
        return {"seed": self.seed, "epoch": self.epoch, "position": self.position,
                "samples_per_epoch": self.samples_per_epoch, "frame_counts": list(self.frame_counts)}

    def load_state_dict(self, state: dict) -> None:
        """Resume from :meth:`state_dict`; raises if the sequences or epoch size differ."""
        try:
            counts = tuple(int(n) for n in state["frame_counts"])
            spe = int(state["samples_per_epoch"])
            seed, epoch, position = int(state["seed"]), int(state["epoch"]), int(state["position"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"sampler state: malformed ({exc!r})") from None
        if counts != self.frame_counts:
            raise DataError(f"sampler state: saved for sequences with {list(counts)} frames, "
                            f"these have {list(self.frame_counts)}")
        if spe != self.samples_per_epoch:
            raise DataError(f"sampler state: saved with samples_per_epoch {spe}, this sampler has {self.samples_per_epoch}")
        if not 0 <= position <= spe or epoch < 0:
            raise DataError(f"sampler state: epoch {epoch} / position {position} out of range")
        self.seed, self.epoch, self.position = seed, epoch, position
