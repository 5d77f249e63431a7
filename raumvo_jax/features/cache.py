"""Match cache: the matches of every consecutive pair of a sequence, computed once.

Public API (stable; the data loader and the odometry read it):

- ``build_match_cache(root, sequence, matcher, *, image_size=(640, 192),
  stride=1, out_dir=None, ...) -> Path`` computes pairs ``(i, i + stride)``
  of ``ROOT/sequences/NN/image_2`` with every frame resized to ``image_size``
  (W, H) and writes ``out_dir/NN.npz`` (default ``ROOT/matches/NN.npz``).
- ``load_match_cache(path, expect=None) -> MatchCache``.
- ``default_cache_path(root, sequence, folder=None) -> Path`` and ``cache_folder(root, folder=None)``:
  the one rule for where a cache lives, ``ROOT/matches/NN.npz`` (``FOLDER/NN.npz`` when a
  folder of caches is named: ``--matches``, ``data.matches``, ``out_dir``).

File format (one compressed ``.npz`` per sequence, no pickles): ``keypoints_a``
(P, N, 2) float32, ``keypoints_b`` (P, N, 2) float32, ``confidence`` (P, N)
float32, ``counts`` (P,) int32 (pair p holds ``counts[p]`` matches, the rest is
zero padding), ``meta`` (a JSON string: format version, sequence, matcher
settings, image size, stride, number of frames). Pair p is frames
``(p, p + stride)``; P = num_frames - stride; coordinates are pixels of
``image_size``.

Safety: a cache made with other settings (matcher, its parameters, image size,
stride, number of frames) is refused with a message naming the differences,
never silently reused. Work is saved in chunks under ``out_dir/.partial/``
(each written atomically), so a killed run resumes where it stopped; the final
file is written to a temporary name and renamed, so it is never left corrupt.
"""

from __future__ import annotations

import errno
import hashlib
import json
import pathlib
import shutil
from typing import Any, Mapping

import cv2
import numpy as np

from raumvo_jax._atomic import atomic_path
from raumvo_jax.features._api import Features, Matcher
from raumvo_jax.features._types import Matches

__all__ = ["MatchCache", "build_match_cache", "load_match_cache", "default_cache_path", "cache_folder",
           "FORMAT_VERSION"]

FORMAT_VERSION = 1
_ARRAYS = ("keypoints_a", "keypoints_b", "confidence", "counts")


def cache_folder(root, folder=None) -> pathlib.Path:
    """The folder of a data root's match caches: ``folder`` when given, else ``ROOT/matches``."""
    return pathlib.Path(folder) if folder is not None else pathlib.Path(root) / "matches"


def default_cache_path(root, sequence: str, folder=None) -> pathlib.Path:
    """``ROOT/matches/NN.npz`` (``FOLDER/NN.npz`` with ``folder``), where training and odometry look."""
    return cache_folder(root, folder) / f"{sequence}.npz"


class MatchCache:
    """Matches of the pairs ``(i, i + stride)`` of one sequence (see the module docstring).

    Attributes: ``path``, ``sequence``, ``image_size (W, H)``, ``stride``,
    ``settings`` (the matcher's settings dict), ``num_frames``, ``num_pairs``,
    and the padded arrays ``keypoints_a``, ``keypoints_b`` (P, N, 2),
    ``confidence`` (P, N), ``counts`` (P,).
    """

    def __init__(self, path, meta: dict[str, Any], arrays: Mapping[str, np.ndarray]):
        self.path = pathlib.Path(path)
        self.meta = meta
        self.sequence: str = meta["sequence"]
        self.image_size: tuple[int, int] = tuple(int(v) for v in meta["image_size"])
        self.stride: int = int(meta["stride"])
        self.settings: dict[str, Any] = dict(meta["settings"])
        self.num_frames: int = int(meta["num_frames"])
        self.keypoints_a = arrays["keypoints_a"]
        self.keypoints_b = arrays["keypoints_b"]
        self.confidence = arrays["confidence"]
        self.counts = arrays["counts"]
        self.num_pairs: int = int(self.counts.shape[0])

    def pair(self, i: int) -> Matches:
        """Matches of frames ``i`` and ``i + stride``, in pixels of ``image_size``."""
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"{self.path}: pair {i} out of range [0, {self.num_pairs})")
        n = int(self.counts[i])
        return Matches(self.keypoints_a[i, :n].copy(), self.keypoints_b[i, :n].copy(), self.confidence[i, :n].copy())

    def __repr__(self) -> str:
        return (f"MatchCache({str(self.path)!r}, sequence={self.sequence!r}, pairs={self.num_pairs}, "
                f"image_size={self.image_size}, stride={self.stride}, matcher={self.settings.get('matcher')!r})")


def _identity(sequence: str, settings: Mapping[str, Any], image_size, stride: int, num_frames: int) -> dict[str, Any]:
    # the fields that decide whether a cache answers a request; JSON round-trip normalises tuples
    return json.loads(json.dumps({
        "sequence": str(sequence),
        "settings": dict(settings),
        "image_size": [int(image_size[0]), int(image_size[1])],
        "stride": int(stride),
        "num_frames": int(num_frames),
    }, sort_keys=True))


def _differences(cached: Mapping[str, Any], expected: Mapping[str, Any]) -> list[str]:
    """Human-readable list of the keys of ``expected`` whose values differ in ``cached``."""
    out = []
    for key, want in expected.items():
        if key == "settings":
            have_settings = cached.get("settings", {})
            for k, v in dict(want).items():
                if k not in have_settings:
                    out.append(f"settings.{k}: cache has none, wanted {v!r}")
                elif json.loads(json.dumps(have_settings[k])) != json.loads(json.dumps(v)):
                    out.append(f"{k}: cache has {have_settings[k]!r}, wanted {v!r}")
            for k in have_settings:
                if k not in want:
                    out.append(f"{k}: cache has {have_settings[k]!r}, wanted none")
            continue
        have = cached.get(key, cached.get("settings", {}).get(key, _MISSING))
        if have is _MISSING:
            out.append(f"{key}: cache has none, wanted {want!r}")
        elif json.loads(json.dumps(have)) != json.loads(json.dumps(want)):
            out.append(f"{key}: cache has {have!r}, wanted {want!r}")
    return out


_MISSING = object()


def _read_npz(path: pathlib.Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: match cache not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            meta = json.loads(str(data["meta"])) if "meta" in names else None
            arrays = {k: data[k] for k in _ARRAYS if k in names}
    except Exception as exc:  # a truncated zip, a pickle, bad JSON: all one message
        raise ValueError(f"{path}: unreadable match cache ({type(exc).__name__}: {exc})") from exc
    missing = ([] if meta is not None else ["meta"]) + [k for k in _ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a match cache (missing {', '.join(missing)})")
    return meta, arrays


def _check_arrays(path, meta, arrays) -> None:
    if meta.get("format") != "raumvo-match-cache" or int(meta.get("version", -1)) != FORMAT_VERSION:
        raise ValueError(f"{path}: not a raumvo match cache of format version {FORMAT_VERSION} "
                         f"(found {meta.get('format')!r} version {meta.get('version')!r})")
    counts = arrays["counts"]
    p = counts.shape[0] if counts.ndim == 1 else -1
    n = arrays["confidence"].shape[1] if arrays["confidence"].ndim == 2 else -1
    ok = (p >= 0 and n >= 0 and arrays["keypoints_a"].shape == (p, n, 2) and arrays["keypoints_b"].shape == (p, n, 2)
          and arrays["confidence"].shape == (p, n) and (p == 0 or (counts.min() >= 0 and counts.max() <= n)))
    if not ok:
        raise ValueError(f"{path}: inconsistent match cache arrays "
                         f"{ {k: tuple(v.shape) for k, v in arrays.items()} }")
    expected_pairs = int(meta["num_frames"]) - int(meta["stride"])
    if p != max(expected_pairs, 0):
        raise ValueError(f"{path}: holds {p} pairs, but {meta['num_frames']} frames at stride {meta['stride']} "
                         f"give {expected_pairs}")


def load_match_cache(path, expect: Mapping[str, Any] | None = None) -> MatchCache:
    """Load a match cache and check it against ``expect``.

    path: an ``.npz`` written by :func:`build_match_cache`.
    expect: optional mapping of what the caller needs: any of ``image_size``
        (W, H), ``stride``, ``sequence``, ``num_frames``, ``settings`` (a
        whole matcher settings dict, compared key by key both ways) or single
        matcher settings such as ``matcher="sift"`` or ``max_keypoints=2000``.
        Any difference raises ``ValueError`` naming each key with the cached
        and the expected value.
    """
    path = pathlib.Path(path)
    meta, arrays = _read_npz(path)
    _check_arrays(path, meta, arrays)
    if expect:
        diffs = _differences(meta, dict(expect))
        if diffs:
            raise ValueError(f"{path}: match cache made with other settings ({'; '.join(diffs)}); "
                             "rebuild it with `raumvo match` or point to the right cache")
    return MatchCache(path, meta, arrays)


# ---------------------------------------------------------------------------------------------
# frames of a KITTI-layout sequence


class _FrameSource:
    """Grey frames of ``ROOT/sequences/NN/image_2`` through the project's KITTI reader
    (``raumvo_jax.data.open_kitti_sequence``, which checks folders, calib and image sizes first)."""

    def __init__(self, root, sequence: str, camera: str = "image_2"):
        from raumvo_jax.data import open_kitti_sequence

        self.sequence = open_kitti_sequence(root, sequence, camera=camera, stride=1, min_frames=2)
        self.num_frames = self.sequence.num_frames

    def rgb(self, i: int, image_size) -> np.ndarray:
        from raumvo_jax.data import resize_image

        return resize_image(self.sequence.image(i), image_size)

    def gray(self, i: int, image_size) -> np.ndarray:
        return cv2.cvtColor(self.rgb(i, image_size), cv2.COLOR_RGB2GRAY)


def _atomic_savez(path: pathlib.Path, **arrays) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def _pack(matches: list[Matches], width: int | None = None) -> dict[str, np.ndarray]:
    counts = np.array([m.num_matches for m in matches], np.int32)
    n = int(width if width is not None else max([1, *counts.tolist()]))
    p = len(matches)
    kpa = np.zeros((p, n, 2), np.float32)
    kpb = np.zeros((p, n, 2), np.float32)
    conf = np.zeros((p, n), np.float32)
    for i, m in enumerate(matches):
        c = m.num_matches
        kpa[i, :c] = m.keypoints_a
        kpb[i, :c] = m.keypoints_b
        conf[i, :c] = m.confidence
    return {"keypoints_a": kpa, "keypoints_b": kpb, "confidence": conf, "counts": counts}


def _unpack(arrays: Mapping[str, np.ndarray]) -> list[Matches]:
    return [Matches(arrays["keypoints_a"][i, :c], arrays["keypoints_b"][i, :c], arrays["confidence"][i, :c])
            for i, c in enumerate(arrays["counts"].tolist())]


def build_match_cache(root, sequence: str, matcher: Matcher, *, image_size=(640, 192), stride: int = 1,
                      out_dir=None, chunk_pairs: int = 100, overwrite: bool = False, progress: bool = True,
                      frames=None) -> pathlib.Path:
    """Compute and store the matches of pairs ``(i, i + stride)`` of one sequence.

    root: KITTI-layout folder (``ROOT/sequences/NN/image_2/*.png`` and
    ``calib.txt``, read by ``raumvo_jax.data.open_kitti_sequence``);
    sequence: its name, e.g. ``"00"``; matcher: a :class:`Matcher`
    (``get_matcher("sift")``); image_size: (W, H) every frame is resized to
    (the network size, so the cached pixels are those the training uses);
    out_dir: folder of the cache (default ``ROOT/matches``); chunk_pairs:
    pairs per resumable chunk; overwrite: replace a cache made with other
    settings instead of refusing. ``frames`` (optional) is an object with
    ``num_frames`` and ``gray(i, image_size) -> (H, W) uint8`` standing in
    for the folder reader (and ``rgb(i, image_size) -> (H, W, 3) uint8`` for
    a matcher with ``color = True``, which detects in RGB frames).
    Returns the path of the cache. An up-to-date cache is left as it is.
    """
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if len(image_size) != 2 or min(int(v) for v in image_size) < 16:
        raise ValueError(f"image_size must be (W, H) with both >= 16, got {tuple(image_size)}")
    if int(chunk_pairs) < 1:
        raise ValueError(f"chunk_pairs must be >= 1, got {chunk_pairs}")
    source = frames if frames is not None else _FrameSource(root, sequence)
    color = bool(getattr(matcher, "color", False))
    if color and not callable(getattr(source, "rgb", None)):
        raise ValueError(f"matcher {matcher.settings.get('matcher')!r} detects in colour frames, but the frames "
                         "given have no rgb(i, image_size)")
    frame = source.rgb if color else source.gray
    num_frames = int(source.num_frames)
    num_pairs = num_frames - int(stride)
    if num_pairs < 1:
        raise ValueError(f"sequence {sequence}: {num_frames} frames give no pair at stride {stride}")
    identity = _identity(sequence, matcher.settings, image_size, stride, num_frames)
    out_dir = cache_folder(root, out_dir)
    final = default_cache_path(root, sequence, out_dir)
    # before any work: outputs in the way are OS errors on the output's own path (not a
    # temporary .partial name, not "match cache not found" for a folder called NN.npz)
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(out_dir))
    if final.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a match cache file", str(final))
    if final.exists():
        meta, _ = _read_npz(final)
        diffs = _differences(meta, identity)
        if not diffs:
            return final
        if not overwrite:
            raise ValueError(f"{final}: exists and was made with other settings ({'; '.join(diffs)}); "
                             "pass --overwrite to replace it or --out to write elsewhere")
    key = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]
    partial = out_dir / ".partial" / f"{sequence}-{key}"
    partial.mkdir(parents=True, exist_ok=True)
    meta_json = json.dumps({"format": "raumvo-match-cache", "version": FORMAT_VERSION, **identity}, sort_keys=True)

    chunks = [(s, min(s + int(chunk_pairs), num_pairs)) for s in range(0, num_pairs, int(chunk_pairs))]
    done: dict[int, list[Matches]] = {}
    for start, end in chunks:
        path = partial / f"pairs_{start:07d}_{end:07d}.npz"
        if path.exists():
            try:
                meta, arrays = _read_npz(path)
                if meta == json.loads(meta_json) and arrays["counts"].shape == (end - start,):
                    done[start] = _unpack(arrays)
                    continue
            except ValueError:
                pass
            path.unlink()  # unreadable or foreign chunk: recompute it

    from tqdm.auto import tqdm

    bar = tqdm(total=num_pairs, initial=sum(len(v) for v in done.values()), unit="pair",
               desc=f"match {sequence} ({matcher.settings.get('matcher')})", disable=not progress)
    features: dict[int, Features] = {}

    def feats(i: int) -> Features:
        if i not in features:
            features[i] = matcher.detect(frame(i, image_size), name=f"sequence {sequence} frame {i}")
        return features[i]

    try:
        for start, end in chunks:
            if start in done:
                continue
            results = []
            for i in range(start, end):
                results.append(matcher.match(feats(i), feats(i + stride)))
                for j in [j for j in features if j <= i]:
                    del features[j]
                bar.update(1)
            _atomic_savez(partial / f"pairs_{start:07d}_{end:07d}.npz", meta=np.array(meta_json), **_pack(results))
            done[start] = results
    finally:
        bar.close()

    all_matches = [m for start, _ in chunks for m in done[start]]
    _atomic_savez(final, meta=np.array(meta_json), **_pack(all_matches))
    shutil.rmtree(partial, ignore_errors=True)
    try:
        (out_dir / ".partial").rmdir()
    except OSError:
        pass
    return final


def match_world(root, names, size, matcher: str = "sift", progress: bool = True) -> list[str]:
    """Match caches ``root/matches/NN.npz`` of the named sequences at ``size`` (W, H) with the
    named matcher (an up-to-date cache is kept); returns their paths."""
    from raumvo_jax.features._api import get_matcher

    m = get_matcher(matcher)
    return [str(build_match_cache(str(root), name, m, image_size=tuple(size), progress=progress)) for name in names]
