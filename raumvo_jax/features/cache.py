"""Match cache: the matches of every consecutive pair of a sequence, computed once.

Public API (stable; the data loader and the odometry read it):

- ``build_match_cache(root, sequence, matcher, *, image_size=(640, 192),
  stride=1, out_dir=None, ...) -> Path`` computes pairs ``(i, i + stride)``
  of ``ROOT/sequences/NN/image_2`` with every frame resized to ``image_size``
  (W, H) and writes ``out_dir/NN.npz`` (default ``ROOT/matches/NN.npz``).
- ``load_match_cache(path, expect=None, sequence=None) -> MatchCache``.
- ``default_cache_path(root, sequence, folder=None) -> Path`` and ``cache_folder(root, folder=None)``:
  the one rule for where a cache lives, ``ROOT/matches/NN.npz`` (``FOLDER/NN.npz`` when a
  folder of caches is named: ``--matches``, ``data.matches``, ``out_dir``).

File format (one compressed ``.npz`` per sequence, no pickles): ``keypoints_a``
(P, N, 2) float32, ``keypoints_b`` (P, N, 2) float32, ``confidence`` (P, N)
float32, ``counts`` (P,) int32 (pair p holds ``counts[p]`` matches, the rest is
zero padding), ``meta`` (a JSON string: format version, sequence, matcher
settings, image size, stride, number of frames, and ``inputs``, the digest of
the images it was made from). Pair p is frames ``(p, p + stride)``;
P = num_frames - stride; coordinates are pixels of ``image_size``.

The digest (``inputs``): the source images' size (W, H), every image file's name
and size in bytes, and the SHA-256 of a sample of 16 files spread over the
sequence (first and last included). It survives a copy or a ``git clone`` (no
modification times, which those change), and a ``raumvo synth --overwrite``
that renders other images changes it (sizes and sampled contents); an edit that
keeps an unsampled file's size is not seen. Format version 1 caches (before
the digest) are refused on load with the command that rebuilds them.

Safety: a cache made with other settings (matcher, its parameters, image size,
stride, number of frames) is refused with a message naming the differences,
never silently reused. A cache whose images changed (stale) is rebuilt by
:func:`build_match_cache` and refused by ``load_match_cache(..., sequence=)``,
as training and odometry load it; every load checks the values (finite
keypoints inside the image, confidences in [0, 1], counts in range) and names
the first bad entry. Work is saved in chunks under ``out_dir/.partial/`` (each
written atomically), so a killed run resumes where it stopped; the final file
is written to a temporary name and renamed, so it is never left corrupt.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import pathlib
import shutil
from typing import Any, Callable, Mapping

import cv2
import numpy as np

from raumvo_jax._atomic import atomic_path
from raumvo_jax.features._api import Features, Matcher
from raumvo_jax.features._types import Matches

__all__ = ["MatchCache", "build_match_cache", "load_match_cache", "default_cache_path", "cache_folder",
           "FORMAT_VERSION"]

FORMAT_VERSION = 2  # 2: the inputs digest and value checks
_SAMPLE = 16  # files whose content is hashed into the digest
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


def _rebuild(meta: Mapping[str, Any], path: pathlib.Path, root=None) -> str:
    """The ``raumvo match`` command that rebuilds the cache ``path`` with ``meta``'s settings."""
    settings = meta.get("settings") or {}
    size = meta.get("image_size") or ["W", "H"]
    root = "ROOT" if root is None else os.fspath(root)
    cmd = (f"raumvo match --data {root} --seqs {meta.get('sequence', 'NN')} "
           f"--matcher {settings.get('matcher', 'sift')} --image-size {size[0]} {size[1]}")
    if meta.get("stride", 1) != 1:
        cmd += f" --stride {meta['stride']}"
    if "max_keypoints" in settings:
        cmd += f" --max-keypoints {settings['max_keypoints']}"
    if settings.get("subpixel") is False:
        cmd += " --no-subpixel"
    if root == "ROOT" or pathlib.Path(path).parent != pathlib.Path(root) / "matches":
        cmd += f" --out {pathlib.Path(path).parent}"
    return f"rebuild it with `{cmd}`"


def _check_arrays(path, meta, arrays, root=None) -> None:
    """Format, shapes, counts and values; the first bad entry named (root: for the rebuild command)."""
    if meta.get("format") != "raumvo-match-cache":
        raise ValueError(f"{path}: not a raumvo match cache (found format {meta.get('format')!r})")
    if meta.get("version") == 1:
        raise ValueError(f"{path}: match cache of format version 1, which records no digest of its images (so whether "
                         f"they changed cannot be told); {_rebuild(meta, path, root)}")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: not a raumvo match cache of format version {FORMAT_VERSION} "
                         f"(found version {meta.get('version')!r})")
    counts, conf = arrays["counts"], arrays["confidence"]
    p = counts.shape[0] if counts.ndim == 1 else -1
    n = conf.shape[1] if conf.ndim == 2 else -1
    if not (p >= 0 and n >= 0 and arrays["keypoints_a"].shape == (p, n, 2) == arrays["keypoints_b"].shape
            and conf.shape == (p, n) and np.issubdtype(counts.dtype, np.integer)):
        raise ValueError(f"{path}: inconsistent match cache arrays "
                         f"{ {k: (tuple(v.shape), str(v.dtype)) for k, v in arrays.items()} }")
    expected_pairs = int(meta["num_frames"]) - int(meta["stride"])
    if p != max(expected_pairs, 0):
        raise ValueError(f"{path}: holds {p} pairs, but {meta['num_frames']} frames at stride {meta['stride']} "
                         f"give {expected_pairs}")
    _check_values(path, meta, arrays, n)


def _within(a: np.ndarray, low: float, high: float) -> bool:
    """Every entry of ``a`` finite and in [low, high] (two reductions: NaN fails both comparisons)."""
    with np.errstate(invalid="ignore"):
        return a.size == 0 or bool(a.min() >= low and a.max() <= high)


def _check_values(path, meta, arrays, n: int) -> None:
    """Counts in [0, N]; of each pair's first ``counts[p]`` entries: finite keypoints inside the image
    (pixel centres at integer coordinates: [-0.5, W - 0.5] x [-0.5, H - 0.5]), confidences in [0, 1].
    Whole arrays are checked first (the padding is zeros); only a failure looks for the first bad
    entry among the used ones."""
    counts = arrays["counts"]
    bad = np.flatnonzero((counts < 0) | (counts > n))
    if bad.size:
        raise ValueError(f"{path}: counts[{bad[0]}] = {counts[bad[0]]} is outside [0, {n}] (the padded width)")
    w, h = (int(v) for v in meta["image_size"])
    used = lambda: np.arange(n)[None, :] < counts[:, None]  # noqa: E731  (P, N): the entries in use
    for name in ("keypoints_a", "keypoints_b"):
        kp = arrays[name]
        if _within(kp[..., 0], -0.5, w - 0.5) and _within(kp[..., 1], -0.5, h - 0.5):
            continue
        with np.errstate(invalid="ignore"):
            inside = (kp[..., 0] >= -0.5) & (kp[..., 0] <= w - 0.5) & (kp[..., 1] >= -0.5) & (kp[..., 1] <= h - 0.5)
        bad = np.argwhere(used() & ~inside)
        if bad.size:
            i, j = bad[0]
            raise ValueError(f"{path}: {name}[{i}, {j}] = ({kp[i, j, 0]:g}, {kp[i, j, 1]:g}) is not a finite point "
                             f"inside the cache's {w}x{h} image")
    conf = arrays["confidence"]
    if not _within(conf, 0.0, 1.0):
        with np.errstate(invalid="ignore"):
            bad = np.argwhere(used() & ~((conf >= 0.0) & (conf <= 1.0)))
        if bad.size:
            i, j = bad[0]
            raise ValueError(f"{path}: confidence[{i}, {j}] = {conf[i, j]:g} is not in [0, 1]")


# ---------------------------------------------------------------------------------------------
# the digest of the images a cache is made from


def _file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def input_digest(paths, source_size) -> dict[str, Any]:
    """The ``inputs`` record of a cache: ``source_size`` [W, H] of the images, ``frames`` [[file name,
    bytes]] of every image in order, ``sample`` {frame index: SHA-256} of 16 files spread evenly."""
    sample = sorted({int(round(v)) for v in np.linspace(0, len(paths) - 1, min(len(paths), _SAMPLE))})
    return {"source_size": None if source_size is None else [int(v) for v in source_size],
            "frames": [[os.path.basename(p), os.path.getsize(p)] for p in paths],
            "sample": {str(i): _file_sha256(paths[i]) for i in sample}}


def input_changes(recorded, files: Mapping[int, str], source_size=None, complete: bool = True) -> str | None:
    """What differs between the images a cache was made from (its ``inputs``) and ``files``, or None.

    files: {frame index in the folder: image path} (a strided reader passes the frames it keeps);
    complete: ``files`` is the whole folder, so a count that differs is a change too. The phrase
    names the first change: the count, the image size, a file's name or size, a sampled content.
    """
    if not recorded:
        return "it records no digest of its images (made from frames in memory)"
    frames = recorded["frames"]
    if complete and len(files) != len(frames):
        return f"the folder holds {len(files)} images, the cache was made from {len(frames)}"
    was = recorded.get("source_size")
    if source_size is not None and was is not None and [int(v) for v in source_size] != was:
        return f"the images are {source_size[0]}x{source_size[1]}, the cache was made from {was[0]}x{was[1]} images"
    for i, path in sorted(files.items()):
        if i >= len(frames):
            return f"frame {i} ({path}) is beyond the {len(frames)} images the cache was made from"
        name, size = frames[i]
        if os.path.basename(path) != name:
            return f"frame {i} is {os.path.basename(path)}, the cache was made from {name}"
        if os.path.getsize(path) != size:
            return f"{path} holds {os.path.getsize(path)} bytes, the cache was made from one of {size}"
    for key, digest in recorded["sample"].items():
        if int(key) in files and _file_sha256(files[int(key)]) != digest:
            return f"{files[int(key)]} is not the image the cache was made from (another SHA-256)"
    return None


def _sequence_root(sequence):
    """ROOT of ``ROOT/sequences/NN/<camera>/<frame>``, or None for another layout."""
    parts = pathlib.Path(sequence.paths[0]).parents
    return parts[3] if len(parts) > 3 and parts[2].name == "sequences" else None


def load_match_cache(path, expect: Mapping[str, Any] | None = None, sequence=None) -> MatchCache:
    """Load a match cache and check it: its arrays' shapes and values, ``expect`` and ``sequence``.

    path: an ``.npz`` written by :func:`build_match_cache`.
    expect: optional mapping of what the caller needs: any of ``image_size``
        (W, H), ``stride``, ``sequence``, ``num_frames``, ``settings`` (a
        whole matcher settings dict, compared key by key both ways) or single
        matcher settings such as ``matcher="sift"`` or ``max_keypoints=2000``.
        Any difference raises ``ValueError`` naming each key with the cached
        and the expected value.
    sequence: optional ``raumvo_jax.data.Sequence`` the cache is used with
        (its ``paths``, ``frame_ids``, ``stride``, ``image_size``): a cache whose
        images changed since it was built (:func:`input_changes`) raises a
        one-line ``ValueError`` naming the cache, the change and the command
        that rebuilds it.
    """
    path = pathlib.Path(path)
    meta, arrays = _read_npz(path)
    _check_arrays(path, meta, arrays, None if sequence is None else _sequence_root(sequence))
    if expect:
        diffs = _differences(meta, dict(expect))
        if diffs:
            raise ValueError(f"{path}: match cache made with other settings ({'; '.join(diffs)}); "
                             "rebuild it with `raumvo match` or point to the right cache")
    if sequence is not None:
        files = dict(zip((int(i) for i in sequence.frame_ids), sequence.paths))
        change = input_changes(meta.get("inputs"), files, sequence.image_size, complete=int(sequence.stride) == 1)
        if change:
            raise ValueError(f"{path}: stale match cache of sequence {sequence.name}: {change}; "
                             f"{_rebuild(meta, path, _sequence_root(sequence))}")
    return MatchCache(path, meta, arrays)


# ---------------------------------------------------------------------------------------------
# frames of a KITTI-layout sequence


class _FrameSource:
    """Grey frames of ``ROOT/sequences/NN/image_2`` through the project's KITTI reader
    (``raumvo_jax.data.open_kitti_sequence``, which checks folders, calib and image sizes first);
    ``paths`` and ``image_size`` (W, H) of the files, for the cache's digest."""

    def __init__(self, root, sequence: str, camera: str | None = None):
        from raumvo_jax.data import open_kitti_sequence

        self.sequence = open_kitti_sequence(root, sequence, camera=camera, stride=1, min_frames=2)
        self.num_frames = self.sequence.num_frames
        self.paths = self.sequence.paths
        self.image_size = self.sequence.image_size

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


def _frame_reader(source, matcher: Matcher) -> Callable[[int, Any], np.ndarray]:
    """``source.rgb`` for a matcher that detects in colour frames (``color = True``), else ``gray``."""
    if not getattr(matcher, "color", False):
        return source.gray
    if not callable(getattr(source, "rgb", None)):
        raise ValueError(f"matcher {matcher.settings.get('matcher')!r} detects in colour frames, but the frames "
                         "given have no rgb(i, image_size)")
    return source.rgb


def _needs_build(final: pathlib.Path, identity, paths, overwrite: bool, log) -> bool:
    """False when ``final`` answers the request (same settings, same images); True when it is to be
    (re)built. A cache of other settings is refused unless ``overwrite``; a stale one is rebuilt.
    Outputs in the way are OS errors on the output's own path (not a temporary ``.partial`` name,
    not "match cache not found" for a folder called NN.npz)."""
    if final.parent.exists() and not final.parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(final.parent))
    if final.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a match cache file", str(final))
    if not final.exists():
        return True
    meta, _ = _read_npz(final)
    diffs = _differences(meta, identity)
    if diffs and not overwrite:
        raise ValueError(f"{final}: exists and was made with other settings ({'; '.join(diffs)}); "
                         "pass --overwrite to replace it or --out to write elsewhere")
    if diffs:
        return True
    if meta.get("version") != FORMAT_VERSION:
        log(f"{final}: made by format version {meta.get('version')}, which records no digest of its images; rebuilding")
        return True
    change = None if paths is None else input_changes(meta.get("inputs"), dict(enumerate(paths)))
    if change:
        log(f"{final}: stale ({change}); rebuilding")
    return change is not None


def _saved_chunks(partial: pathlib.Path, chunks, meta: Mapping[str, Any]) -> dict[int, list[Matches]]:
    """The chunks a killed run left in ``partial`` that belong to this request; others are removed."""
    done: dict[int, list[Matches]] = {}
    for start, end in chunks:
        path = partial / f"pairs_{start:07d}_{end:07d}.npz"
        if path.exists():
            try:
                saved, arrays = _read_npz(path)
                if saved == meta and arrays["counts"].shape == (end - start,):
                    done[start] = _unpack(arrays)
                    continue
            except ValueError:
                pass
            path.unlink()  # unreadable or foreign chunk: recompute it
    return done


def _match_chunks(matcher: Matcher, frame, sequence: str, image_size, stride: int, chunks, done, partial,
                  meta_json: str, bar) -> None:
    """Match the pairs of every chunk not in ``done``, saving each chunk atomically as it completes."""
    features: dict[int, Features] = {}

    def feats(i: int) -> Features:
        if i not in features:
            features[i] = matcher.detect(frame(i, image_size), name=f"sequence {sequence} frame {i}")
        return features[i]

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


def _check_build_options(stride, image_size, chunk_pairs) -> None:
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if len(image_size) != 2 or min(int(v) for v in image_size) < 16:
        raise ValueError(f"image_size must be (W, H) with both >= 16, got {tuple(image_size)}")
    if int(chunk_pairs) < 1:
        raise ValueError(f"chunk_pairs must be >= 1, got {chunk_pairs}")


def build_match_cache(root, sequence: str, matcher: Matcher, *, image_size=(640, 192), stride: int = 1,
                      out_dir=None, chunk_pairs: int = 100, overwrite: bool = False, progress: bool = True,
                      frames=None, log: Callable[[str], None] | None = None) -> pathlib.Path:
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
    a matcher with ``color = True``, which detects in RGB frames); with
    ``paths`` (the image files) and ``image_size`` it is digested like the
    folder, without them the cache records no digest (training and odometry
    then refuse it). log: called with a line when a stale cache is rebuilt.
    Returns the path of the cache. An up-to-date cache (same settings, same
    images) is left as it is; a stale one is rebuilt.
    """
    _check_build_options(stride, image_size, chunk_pairs)
    source = frames if frames is not None else _FrameSource(root, sequence)
    frame = _frame_reader(source, matcher)
    num_frames, stride = int(source.num_frames), int(stride)
    if num_frames - stride < 1:
        raise ValueError(f"sequence {sequence}: {num_frames} frames give no pair at stride {stride}")
    identity = _identity(sequence, matcher.settings, image_size, stride, num_frames)
    final = default_cache_path(root, sequence, out_dir)
    paths = getattr(source, "paths", None)
    if not _needs_build(final, identity, paths, overwrite, log or (lambda line: None)):
        return final
    inputs = None if paths is None else input_digest(paths, getattr(source, "image_size", None))
    meta_json = json.dumps({"format": "raumvo-match-cache", "version": FORMAT_VERSION, **identity, "inputs": inputs},
                           sort_keys=True)
    partial = final.parent / ".partial" / f"{sequence}-{hashlib.sha256(meta_json.encode()).hexdigest()[:12]}"
    partial.mkdir(parents=True, exist_ok=True)
    num_pairs = num_frames - stride
    chunks = [(s, min(s + int(chunk_pairs), num_pairs)) for s in range(0, num_pairs, int(chunk_pairs))]
    done = _saved_chunks(partial, chunks, json.loads(meta_json))

    from tqdm.auto import tqdm

    with tqdm(total=num_pairs, initial=sum(len(v) for v in done.values()), unit="pair",
              desc=f"match {sequence} ({matcher.settings.get('matcher')})", disable=not progress) as bar:
        _match_chunks(matcher, frame, sequence, image_size, stride, chunks, done, partial, meta_json, bar)
    _atomic_savez(final, meta=np.array(meta_json), **_pack([m for start, _ in chunks for m in done[start]]))
    shutil.rmtree(partial, ignore_errors=True)
    try:
        (final.parent / ".partial").rmdir()
    except OSError:
        pass
    return final


def match_world(root, names, size, matcher: str = "sift", progress: bool = True) -> list[str]:
    """Match caches ``root/matches/NN.npz`` of the named sequences at ``size`` (W, H) with the
    named matcher (an up-to-date cache is kept); returns their paths."""
    from raumvo_jax.features._api import get_matcher

    m = get_matcher(matcher)
    return [str(build_match_cache(str(root), name, m, image_size=tuple(size), progress=progress)) for name in names]
