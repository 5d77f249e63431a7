"""SuperGlue (Sarlin, DeTone, Malisiewicz, Rabinovich, CVPR 2020) as a Flax Linen module,
and the SuperPoint + SuperGlue matcher.

A port of the published architecture that reproduces the official PyTorch model
(magicleap/SuperGluePretrainedNetwork, ``models/superglue.py``) given the same
weights (``raumvo_jax.features.convert.superglue_variables``):

- keypoints normalised by the image size (centre, divide by 0.7 max(W, H));
- keypoint encoder: MLP 3 -> 32 -> 64 -> 128 -> 256 -> D on (x, y, score)
  (BatchNorm + ReLU between layers), added to the descriptors;
- attentional GNN: ``gnn_layers`` alternating "self" and "cross" layers (the
  outdoor and indoor models both use 9 of each), each a 4-head attention whose
  message is merged with the input by an MLP 2D -> 2D -> D, added residually;
- final linear projection, scores ``<d_a, d_b> / sqrt(D)``;
- optimal transport with a learned dustbin score, ``sinkhorn_iterations`` of
  log-space Sinkhorn, result multiplied by M + N;
- mutual nearest neighbours whose assignment probability exceeds
  ``match_threshold``.

PyTorch's ``Conv1d(kernel_size=1)`` on (B, C, N) is ``Dense`` on (B, N, C)
here. The official attention splits channels as ``view(B, dim, heads, N)``:
channel ``c = d * heads + h``, which is the ``(..., dim, heads)`` reshape below.
Batch norm runs on its stored statistics (inference only).

Padding for jit: keypoint sets are padded to a fixed size with a mask; padded
keys are excluded from attention and padded rows/columns from optimal transport
(their Sinkhorn marginals use the true counts M and N), so the result on the
real keypoints equals the official model run on the unpadded sets.
"""

from __future__ import annotations

import hashlib
import pathlib
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.features._api import Features
from raumvo_jax.features._image import as_gray_float
from raumvo_jax.features._types import Matches
from raumvo_jax.features.superpoint import SuperPoint

__all__ = ["SuperGlue", "SuperGlueOutput", "SuperGlueMatcher", "normalize_keypoints", "log_optimal_transport"]

_NEG = -1e30  # "minus infinity" for masked attention logits that keeps all-masked rows finite


class SuperGlueOutput(NamedTuple):
    """matches0 (B, M) int32 index into set 1 or -1; matches1 (B, N) likewise;
    matching_scores0 (B, M), matching_scores1 (B, N) float in [0, 1];
    log_assignment (B, M + 1, N + 1) (last row/column: dustbin; -inf at padding)."""

    matches0: jax.Array
    matches1: jax.Array
    matching_scores0: jax.Array
    matching_scores1: jax.Array
    log_assignment: jax.Array


def normalize_keypoints(keypoints, image_size):
    """keypoints (B, N, 2) pixels, image_size (B, 2) as (W, H) -> centred, divided by 0.7 max(W, H)."""
    size = image_size.astype(keypoints.dtype)
    center = size / 2
    scaling = jnp.max(size, axis=-1, keepdims=True) * 0.7
    return (keypoints - center[:, None, :]) / scaling[:, None, :]


class MLP(nn.Module):
    """Dense layers with BatchNorm + ReLU between them; submodule names follow the official
    ``nn.Sequential`` indices (``dense_0``, ``bn_1``, ``dense_3``, ...) for the converter."""

    channels: Sequence[int]  # output widths of the dense layers

    @nn.compact
    def __call__(self, x):
        index = 0
        for i, c in enumerate(self.channels):
            x = nn.Dense(c, name=f"dense_{index}")(x)
            index += 1
            if i < len(self.channels) - 1:
                x = nn.BatchNorm(use_running_average=True, momentum=0.9, epsilon=1e-5, name=f"bn_{index}")(x)
                x = nn.relu(x)
                index += 2
        return x


class MultiHeadedAttention(nn.Module):
    num_heads: int
    d_model: int

    @nn.compact
    def __call__(self, query, key, value, key_mask):
        """query (B, N, C), key/value (B, M, C), key_mask (B, M) bool -> (B, N, C)."""
        dim = self.d_model // self.num_heads
        q, k, v = [nn.Dense(self.d_model, name=f"proj_{i}")(x).reshape(x.shape[0], x.shape[1], dim, self.num_heads)
                   for i, x in enumerate((query, key, value))]
        logits = jnp.einsum("bndh,bmdh->bhnm", q, k) / dim ** 0.5
        logits = jnp.where(key_mask[:, None, None, :], logits, _NEG)
        prob = jax.nn.softmax(logits, axis=-1)
        x = jnp.einsum("bhnm,bmdh->bndh", prob, v).reshape(query.shape[0], query.shape[1], self.d_model)
        return nn.Dense(self.d_model, name="merge")(x)


class AttentionalPropagation(nn.Module):
    feature_dim: int
    num_heads: int = 4

    @nn.compact
    def __call__(self, x, source, source_mask):
        message = MultiHeadedAttention(self.num_heads, self.feature_dim, name="attn")(x, source, source, source_mask)
        return MLP((2 * self.feature_dim, self.feature_dim), name="mlp")(jnp.concatenate([x, message], axis=-1))


def log_optimal_transport(scores, bin_score, mask0, mask1, iterations: int):
    """Log-space Sinkhorn with a dustbin, on padded sets.

    scores (B, M, N); bin_score scalar; mask0 (B, M), mask1 (B, N) bool.
    Returns (B, M + 1, N + 1) log assignment multiplied by (m + n) (the true
    counts), -inf at padded rows and columns. Equals the official
    ``log_optimal_transport`` on the unpadded sets.
    """
    b, m, n = scores.shape
    dtype = scores.dtype
    row_valid = jnp.concatenate([mask0, jnp.ones((b, 1), bool)], axis=1)
    col_valid = jnp.concatenate([mask1, jnp.ones((b, 1), bool)], axis=1)
    bins0 = jnp.broadcast_to(bin_score.astype(dtype), (b, m, 1))
    bins1 = jnp.broadcast_to(bin_score.astype(dtype), (b, 1, n))
    corner = jnp.broadcast_to(bin_score.astype(dtype), (b, 1, 1))
    couplings = jnp.concatenate([jnp.concatenate([scores, bins0], -1), jnp.concatenate([bins1, corner], -1)], 1)
    valid = row_valid[:, :, None] & col_valid[:, None, :]
    couplings = jnp.where(valid, couplings, -jnp.inf)

    ms = jnp.maximum(jnp.sum(mask0, axis=1), 1).astype(dtype)  # (B,); max(., 1) keeps empty sets finite
    ns = jnp.maximum(jnp.sum(mask1, axis=1), 1).astype(dtype)
    norm = -jnp.log(ms + ns)
    log_mu = jnp.concatenate([jnp.broadcast_to(norm[:, None], (b, m)), (jnp.log(ns) + norm)[:, None]], axis=1)
    log_nu = jnp.concatenate([jnp.broadcast_to(norm[:, None], (b, n)), (jnp.log(ms) + norm)[:, None]], axis=1)

    def body(_, uv):
        u, v = uv
        u = jnp.where(row_valid, log_mu - jax.nn.logsumexp(couplings + v[:, None, :], axis=2), 0.0)
        v = jnp.where(col_valid, log_nu - jax.nn.logsumexp(couplings + u[:, :, None], axis=1), 0.0)
        return u, v

    u, v = jax.lax.fori_loop(0, iterations, body, (jnp.zeros_like(log_mu), jnp.zeros_like(log_nu)))
    return couplings + u[:, :, None] + v[:, None, :] - norm[:, None, None]


class SuperGlue(nn.Module):
    """SuperGlue matcher (module docstring).

    ``apply(variables, keypoints0, scores0, descriptors0, mask0, image_size0,
    keypoints1, scores1, descriptors1, mask1, image_size1)`` with keypoints
    (B, M, 2) pixels (x, y), scores (B, M), descriptors (B, M, D), mask (B, M)
    bool, image_size (B, 2) (W, H) of the image the keypoints come from (and
    the same for set 1 with N); returns :class:`SuperGlueOutput`.
    Defaults are the official model's except ``sinkhorn_iterations=20``, the
    official demo's setting (the model's own default is 100).
    """

    descriptor_dim: int = 256
    keypoint_encoder: Sequence[int] = (32, 64, 128, 256)
    gnn_layers: Sequence[str] = ("self", "cross") * 9
    sinkhorn_iterations: int = 20
    match_threshold: float = 0.2

    @nn.compact
    def __call__(self, keypoints0, scores0, descriptors0, mask0, image_size0,
                 keypoints1, scores1, descriptors1, mask1, image_size1) -> SuperGlueOutput:
        d = self.descriptor_dim
        for name, x, shape in (("keypoints0", keypoints0, (2,)), ("keypoints1", keypoints1, (2,)),
                               ("descriptors0", descriptors0, (d,)), ("descriptors1", descriptors1, (d,))):
            if x.ndim != 3 or tuple(x.shape[2:]) != shape:
                raise ValueError(f"SuperGlue: '{name}' must be (B, N, {shape[0]}), got {tuple(x.shape)}")
        for name, x, like in (("scores0", scores0, keypoints0), ("mask0", mask0, keypoints0),
                              ("scores1", scores1, keypoints1), ("mask1", mask1, keypoints1)):
            if tuple(x.shape) != tuple(like.shape[:2]):
                raise ValueError(f"SuperGlue: '{name}' must be {tuple(like.shape[:2])}, got {tuple(x.shape)}")
        bad = [n for n in self.gnn_layers if n not in ("self", "cross")]
        if bad:
            raise ValueError(f"SuperGlue: gnn_layers must be 'self' or 'cross', got {bad}")
        mask0 = mask0.astype(bool)
        mask1 = mask1.astype(bool)

        encoder = MLP(tuple(self.keypoint_encoder) + (d,), name="kenc")
        k0 = normalize_keypoints(keypoints0, image_size0)
        k1 = normalize_keypoints(keypoints1, image_size1)
        desc0 = descriptors0 + encoder(jnp.concatenate([k0, scores0[..., None]], axis=-1))
        desc1 = descriptors1 + encoder(jnp.concatenate([k1, scores1[..., None]], axis=-1))

        for i, kind in enumerate(self.gnn_layers):
            layer = AttentionalPropagation(d, name=f"gnn_{i}")
            if kind == "cross":
                delta0, delta1 = layer(desc0, desc1, mask1), layer(desc1, desc0, mask0)
            else:
                delta0, delta1 = layer(desc0, desc0, mask0), layer(desc1, desc1, mask1)
            desc0, desc1 = desc0 + delta0, desc1 + delta1

        final = nn.Dense(d, name="final_proj")
        scores = jnp.einsum("bnd,bmd->bnm", final(desc0), final(desc1)) / d ** 0.5
        bin_score = self.param("bin_score", lambda _: jnp.asarray(1.0, jnp.float32))
        Z = log_optimal_transport(scores, bin_score, mask0, mask1, self.sinkhorn_iterations)

        inner = Z[:, :-1, :-1]
        max0 = jnp.max(inner, axis=2)
        indices0, indices1 = jnp.argmax(inner, axis=2), jnp.argmax(inner, axis=1)
        m, n = inner.shape[1], inner.shape[2]
        mutual0 = (jnp.arange(m)[None, :] == jnp.take_along_axis(indices1, indices0, axis=1)) & mask0
        mutual1 = (jnp.arange(n)[None, :] == jnp.take_along_axis(indices0, indices1, axis=1)) & mask1
        mscores0 = jnp.where(mutual0, jnp.exp(max0), 0.0)
        mscores1 = jnp.where(mutual1, jnp.take_along_axis(mscores0, indices1, axis=1), 0.0)
        valid0 = mutual0 & (mscores0 > self.match_threshold)
        valid1 = mutual1 & jnp.take_along_axis(valid0, indices1, axis=1)
        matches0 = jnp.where(valid0, indices0, -1).astype(jnp.int32)
        matches1 = jnp.where(valid1, indices1, -1).astype(jnp.int32)
        return SuperGlueOutput(matches0, matches1, mscores0, mscores1, Z)


# ---------------------------------------------------------------------------------------------
# the matcher


def _file_digest(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class SuperGlueMatcher:
    """SuperPoint keypoints matched by SuperGlue; confidence = SuperGlue's matching score.

    superpoint_weights, superglue_weights: the official ``superpoint_v1.pth``
    and ``superglue_outdoor.pth`` / ``superglue_indoor.pth`` (reading .pth
    needs the optional ``torch`` extra) or ``.npz`` files of the same state
    dicts. ``random_seed`` instead builds random weights (for timing and tests
    only: the matches mean nothing). ``num_gnn_layers`` alternates self and
    cross layers; the official indoor and outdoor models have 18. The weight files' digests enter
    ``settings``, so a match cache made with other weights is refused.
    Matches are SuperGlue's (mutual, score > ``match_threshold``); the
    project-wide confidence threshold 0.9 is the paper's. A blank (constant)
    image gives no keypoints, hence zero matches.
    """

    name = "superpoint+superglue"

    def __init__(self, superpoint_weights=None, superglue_weights=None, *, max_keypoints: int = 1024,
                 nms_radius: int = 4, keypoint_threshold: float = 0.005, remove_borders: int = 4,
                 sinkhorn_iterations: int = 20, match_threshold: float = 0.2, num_gnn_layers: int = 18,
                 random_seed: int | None = None):
        from raumvo_jax.features import convert

        if int(max_keypoints) < 1:
            raise ValueError(f"{self.name}: max_keypoints must be >= 1, got {max_keypoints}")
        self.superpoint = SuperPoint(nms_radius=int(nms_radius), keypoint_threshold=float(keypoint_threshold),
                                     max_keypoints=int(max_keypoints), remove_borders=int(remove_borders))
        if int(num_gnn_layers) < 1:
            raise ValueError(f"{self.name}: num_gnn_layers must be >= 1, got {num_gnn_layers}")
        layers = tuple(("self", "cross")[i % 2] for i in range(int(num_gnn_layers)))
        self.superglue = SuperGlue(gnn_layers=layers, sinkhorn_iterations=int(sinkhorn_iterations),
                                   match_threshold=float(match_threshold))
        if random_seed is not None:
            if superpoint_weights is not None or superglue_weights is not None:
                raise ValueError(f"{self.name}: give weight files or random_seed, not both")
            self.sp_variables, self.sg_variables = convert.random_variables(int(random_seed), len(layers))
            weights = {"weights": f"random-{int(random_seed)}"}
        else:
            if superpoint_weights is None or superglue_weights is None:
                raise ValueError(
                    f"{self.name}: needs the official weight files (superpoint_v1.pth and superglue_outdoor.pth, "
                    "which cannot be downloaded here); pass --superpoint-weights and --superglue-weights, "
                    "or use the weight-free default matcher 'sift'")
            sp, sg = pathlib.Path(superpoint_weights), pathlib.Path(superglue_weights)
            self.sp_variables = convert.superpoint_variables(convert.load_state_dict(sp), source=str(sp))
            self.sg_variables = convert.superglue_variables(convert.load_state_dict(sg), source=str(sg),
                                                            num_gnn_layers=len(layers))
            weights = {"superpoint_weights": f"{sp.name}:{_file_digest(sp)}",
                       "superglue_weights": f"{sg.name}:{_file_digest(sg)}"}
        self._settings = {
            "matcher": self.name, **weights, "max_keypoints": int(max_keypoints), "nms_radius": int(nms_radius),
            "keypoint_threshold": float(keypoint_threshold), "remove_borders": int(remove_borders),
            "sinkhorn_iterations": int(sinkhorn_iterations), "match_threshold": float(match_threshold),
            "num_gnn_layers": len(layers),
        }
        self._detect = jax.jit(self.superpoint.apply)
        self._match = jax.jit(self.superglue.apply)

    @property
    def settings(self) -> dict[str, Any]:
        return dict(self._settings)

    def detect(self, image, name: str = "image") -> Features:
        """SuperPoint keypoints (strongest first), scores and descriptors of one image."""
        gray = as_gray_float(image, name)
        if gray.shape[0] < 8 or gray.shape[1] < 8:
            raise ValueError(f"{name}: SuperPoint needs images of at least 8x8 pixels, got {gray.shape}")
        size = (int(gray.shape[1]), int(gray.shape[0]))
        if float(gray.max() - gray.min()) < 1.0 / 255:
            # a blank (constant) image carries no keypoints; the network's flat heatmap would still
            # pass the threshold with some weights, and those points would be noise
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, self.superpoint.descriptor_dim), np.float32),
                            np.zeros((0,), np.float32), size)
        out = self._detect(self.sp_variables, jnp.asarray(gray[None, :, :, None]))
        n = int(np.asarray(out.mask[0]).sum())  # real keypoints come first (sorted by score)
        return Features(np.asarray(out.keypoints[0, :n], np.float32), np.asarray(out.descriptors[0, :n], np.float32),
                        np.asarray(out.scores[0, :n], np.float32), size)

    def match(self, features_a: Features, features_b: Features) -> Matches:
        """SuperGlue on the two keypoint sets, padded to ``max_keypoints`` (one compile)."""
        if features_a.num_keypoints == 0 or features_b.num_keypoints == 0:
            return Matches.empty()
        k = max(self._settings["max_keypoints"], features_a.num_keypoints, features_b.num_keypoints)
        args = [*_padded(features_a, k), *_padded(features_b, k)]
        out = self._match(self.sg_variables, *args)
        m0 = np.asarray(out.matches0[0])
        scores = np.asarray(out.matching_scores0[0])
        keep = np.nonzero(m0 >= 0)[0]
        return Matches(features_a.keypoints[keep].astype(np.float32),
                       features_b.keypoints[m0[keep]].astype(np.float32),
                       np.clip(scores[keep], 0.0, 1.0).astype(np.float32))


def _padded(features: Features, k: int):
    n = features.num_keypoints
    keypoints = np.zeros((1, k, 2), np.float32)
    scores = np.zeros((1, k), np.float32)
    descriptors = np.zeros((1, k, features.descriptors.shape[1]), np.float32)
    mask = np.zeros((1, k), bool)
    keypoints[0, :n] = features.keypoints
    scores[0, :n] = features.scores
    descriptors[0, :n] = features.descriptors
    mask[0, :n] = True
    size = np.array([features.image_size], np.float32)
    return keypoints, scores, descriptors, mask, size
