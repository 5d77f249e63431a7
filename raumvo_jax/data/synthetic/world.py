"""A whole synthetic dataset on disk: :func:`synthesize` (``raumvo synth``), its worker processes,
and :func:`prepare_world` (render or reuse the world the demo and the experiments share).
"""

from __future__ import annotations

import json
import os
import shutil
import time

import cv2

from raumvo_jax.data.synthetic.rig import FRAME_RATE
from raumvo_jax.data.synthetic.writer import _write_text, write_sequence
from raumvo_jax.data.textures import build_atlas

__all__ = ["synthesize", "prepare_world"]


_PROGRESS_QUEUE = None


def _worker_init(queue):
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue
    # one process per core: cv2's own thread pool would only oversubscribe the cores
    cv2.setNumThreads(1)


def _worker_write(root, index, num_frames, size, seed, noise_std):
    queue = _PROGRESS_QUEUE
    return write_sequence(root, index, num_frames, size, seed, noise_std=noise_std,
                          progress=(lambda n: queue.put(n)) if queue is not None else None)


def synthesize(root: str, sequences=11, num_frames: int = 500, size=(640, 192), seed: int = 0,
               overwrite: bool = False, noise_std: float = 0.0, train=None, test=None, progress: bool = True,
               workers: int = 1) -> dict:
    """Write a synthetic KITTI-like dataset; ``sequences`` is a count or a list of indices.

    Refuses a non-empty ``root`` unless ``overwrite``. ``workers`` > 1 renders that many
    sequences at once in separate processes (the output does not depend on it). Writes
    ``root/synth.json`` (settings, split: default train = 00-08, test = 09-10 where present) last.
    """
    indices = list(range(sequences)) if isinstance(sequences, int) else [int(s) for s in sequences]
    if not indices or any(i < 0 or i > 99 for i in indices):
        raise ValueError(f"synth: sequences must be 1..100 indices in 0..99, got {sequences}")
    if num_frames < 3:
        raise ValueError(f"synth: --frames must be >= 3 (a triplet), got {num_frames}")
    W, H = int(size[0]), int(size[1])
    if W < 8 or H < 8:
        raise ValueError(f"synth: --size must be at least 8x8, got {W}x{H}")
    if os.path.exists(root) and not os.path.isdir(root):
        raise ValueError(f"synth: --out {root} exists and is not a folder")
    if os.path.isdir(root) and os.listdir(root) and not overwrite:
        raise ValueError(f"synth: --out {root} is not empty (pass --overwrite to replace its sequences)")
    os.makedirs(root, exist_ok=True)
    seq_dir = os.path.join(root, "sequences")
    if os.path.isdir(seq_dir):  # leftovers of crashed runs
        for entry in os.listdir(seq_dir):
            if entry.startswith(".") and ".partial-" in entry:
                shutil.rmtree(os.path.join(seq_dir, entry), ignore_errors=True)
    if workers < 1:
        raise ValueError(f"synth: --workers must be >= 1, got {workers}")
    workers = min(int(workers), len(indices))
    summaries = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(indices) * num_frames, unit="frame", desc="synth")
    t0 = time.perf_counter()
    try:
        if workers == 1:
            atlas = build_atlas(seed)
            for i in indices:
                summaries.append(write_sequence(root, i, num_frames, (W, H), seed, atlas=atlas, noise_std=noise_std,
                                                progress=bar.update if bar else None))
        else:
            summaries = _synthesize_parallel(root, indices, num_frames, (W, H), seed, noise_std, workers, bar)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    names = [f"{i:02d}" for i in indices]
    train = [n for n in names if int(n) <= 8] if train is None else list(train)
    test = [n for n in names if int(n) in (9, 10)] if test is None else list(test)
    manifest = {"generator": "raumvo_jax.data.synthetic", "seed": seed, "frames": num_frames, "size": [W, H],
                "frame_rate_hz": FRAME_RATE, "noise_std": noise_std, "train": train, "test": test,
                "sequences": summaries}
    _write_text(os.path.join(root, "synth.json"), json.dumps(manifest, indent=1) + "\n")
    manifest["elapsed_s"] = elapsed
    return manifest


def _synthesize_parallel(root, indices, num_frames, size, seed, noise_std, workers, bar):
    """Sequences in ``workers`` spawned processes (not forked: the parent may run JAX threads)."""
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(queue,)) as pool:
        futures = [pool.submit(_worker_write, root, i, num_frames, size, seed, noise_std) for i in indices]
        pending = set(futures)
        while pending:
            try:
                n = queue.get(timeout=0.2)
                if bar is not None:
                    bar.update(n)
            except queue_mod.Empty:
                pass
            pending = {f for f in pending if not f.done()}
            for f in futures:
                if f.done() and f.exception() is not None:
                    for g in futures:
                        g.cancel()
                    raise f.exception()
        while True:  # drain the progress left in the queue
            try:
                n = queue.get_nowait()
            except queue_mod.Empty:
                break
            if bar is not None:
                bar.update(n)
    return [f.result() for f in futures]


def prepare_world(root, train, test, frames: int, size, seed: int, progress: bool = True) -> dict:
    """Render (or reuse) a synthetic world: sequences ``train + test`` (indices) of ``frames``
    frames at ``size`` (W, H), KITTI layout under ``root``; returns its ``synth.json``.

    A world already at ``root`` with the same frames, size, seed and sequences is reused (the
    demo and the experiment scripts share one); any other is replaced.
    """
    root = os.fspath(root)
    indices = [int(i) for i in list(train) + list(test)]
    manifest_path = os.path.join(root, "synth.json")
    if os.path.exists(manifest_path):
        with open(manifest_path) as f:
            manifest = json.load(f)
        have = sorted(int(s["sequence"]) for s in manifest.get("sequences", []))
        if (manifest.get("frames") == frames and list(manifest.get("size", [])) == list(size)
                and manifest.get("seed") == seed and have == sorted(indices)):
            print("      reusing", root)
            return manifest
    if os.path.exists(root):
        shutil.rmtree(root)
    return synthesize(root, sequences=indices, num_frames=frames, size=tuple(size), seed=seed,
                      train=[f"{i:02d}" for i in train], test=[f"{i:02d}" for i in test], progress=progress)
