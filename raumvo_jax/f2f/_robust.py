"""F2F's robust rounds: a batched 8-point consensus, then IRLS with a kernel on the residual.

Why a consensus: with 10-30% uniform outliers and a random translation direction, IRLS
started from the plain least-squares solution converges to a biased fixed
point (the plain solution, and even the translation at the true rotation, is
corrupted; a residual scale from the median stays inflated). A consensus step
finds the inliers first, without any start: K minimal 8-match samples, each
giving an essential-matrix hypothesis (the null vector of its 8 epipolar
rows), scored in one pass over all matches (MSAC: truncated squared Sampson
error), the best one refined on its inliers (local optimisation). The F2F
solve then runs on those inliers and reweights with a kernel of the Sampson
error at a fixed, noise-derived scale (:func:`robust_rounds`, configured by
:class:`Robust`).

Everything is a fixed-shape array program (vmap and jit clean); samples are a
constant table (reproducible, no RNG state). The consensus and the weight
factors are ``stop_gradient``: the solver differentiates the weighted
least-squares problem at the final weights.

Units: the Sampson error of unit bearings is an angle (radians, to first
order): about pixel error / focal length.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.f2f import _cost, _solver
from raumvo_jax.geometry import so3

__all__ = ["Robust"]

SAMPLE_SIZE = 8
KERNELS = ("huber", "cauchy", "biweight")
# Tuning constants of the kernels for 95% efficiency under Gaussian noise,
# in units of the residual scale (sigma).
KERNEL_CONSTANT = {"huber": 1.345, "cauchy": 2.3849, "biweight": 4.685}
# A consensus needs this many inliers before its rotation replaces the start.
SAMPLE_MIN = 8
# MAD -> sigma for Gaussian residuals.
MAD_TO_SIGMA = 1.4826


@functools.lru_cache(maxsize=None)
def _sample_keys(num_hypotheses: int, num_matches: int, seed: int) -> np.ndarray:
    """(K, N) constant random keys: hypothesis k uses the 8 valid matches with the largest keys."""
    return np.random.default_rng(seed).random((num_hypotheses, num_matches)).astype(np.float32)


def epipolar_rows(fa, fb):
    """phi_i = vec(f_a f_b^T) (row-major): (..., N, 3), (..., N, 3) -> (..., N, 9); ``phi . vec(E) = f_a^T E f_b``."""
    return (fa[..., :, :, None] * fb[..., :, None, :]).reshape(fa.shape[:-1] + (9,))


def null_vector(rows):
    """Unit null vector of (..., 8, 9) rows by Householder QR of their transpose -> (..., 9).

    The last column of Q in ``rows^T = Q R``. Elementwise ops only (eight
    reflections), so thousands of them vectorise, where a batched LAPACK ``eigh``
    per 9x9 matrix is slow (docs/notes/issue-14-f2f.md).
    """
    dtype = rows.dtype
    X = jnp.swapaxes(rows, -1, -2)  # (..., 9, 8)
    lead = rows.shape[:-2]
    index = jnp.broadcast_to(jnp.arange(9), lead + (9,))
    reflectors = []
    for k in range(SAMPLE_SIZE):
        x = jnp.where(index >= k, X[..., :, k], jnp.zeros_like(X[..., :, k]))
        norm = jnp.sqrt(jnp.sum(x * x, -1, keepdims=True))
        sign = jnp.where(x[..., k : k + 1] >= 0, 1.0, -1.0).astype(dtype)
        v = x + (index == k).astype(dtype) * (sign * norm)
        vv = jnp.sum(v * v, -1, keepdims=True)
        scale = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0).astype(dtype)
        X = X - (scale * v)[..., :, None] * jnp.sum(v[..., :, None] * X, -2, keepdims=True)
        reflectors.append((v, scale))
    q = (index == 8).astype(dtype)
    for v, scale in reversed(reflectors):
        q = q - scale * jnp.sum(v * q, -1, keepdims=True) * v
    return q


def sampson_terms(fa, fb, E):
    """Epipolar residuals and their squared gradient norms for K hypotheses.

    fa, fb: (N, 3) unit bearings; E: (K, 3, 3) -> r, d: (K, N) with
    ``r = f_a^T E f_b`` and ``d = |P_a E f_b|^2 + |P_b E^T f_a|^2``
    (``P = I - f f^T``, the tangent planes of the bearings), i.e.
    ``|E f_b|^2 + |E^T f_a|^2 - 2 r^2``. The Sampson error (radians, to first
    order the angular distance to the epipolar geometry) is ``|r| / sqrt(d)``.
    ``|E f_b|^2 = vec(E^T E) . vec(f_b f_b^T)``: three (K, 9) x (9, N)
    products instead of (K, N, 3) intermediates.
    """
    k = E.shape[0]
    Et = jnp.swapaxes(E, -1, -2)
    r = E.reshape(k, 9) @ epipolar_rows(fa, fb).T
    norm_b = (Et @ E).reshape(k, 9) @ epipolar_rows(fb, fb).T
    norm_a = (E @ Et).reshape(k, 9) @ epipolar_rows(fa, fa).T
    return r, norm_b + norm_a - 2.0 * r * r


def sampson_normalisation(d, valid):
    """Weights ``1 / d`` (N,) that turn F2F's algebraic residual into the Sampson error.

    Without them an outlier at a large disparity (large ``d``) dominates the
    least-squares fit. ``d`` is floored at 1% of its median over the valid
    matches (a match at the epipole has ``d -> 0``).
    """
    floor = jnp.maximum(1e-2 * masked_median(d, valid), jnp.asarray(1e-20, d.dtype))
    return jnp.where(valid, 1.0 / jnp.maximum(d, floor), 0.0)


def masked_median(x, valid):
    """Median of ``x`` (N,) over ``valid`` entries (lower median); 1 if none."""
    n = jnp.sum(valid)
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    s = jnp.sort(jnp.where(valid, x, big))
    k = jnp.clip((n - 1) // 2, 0, x.shape[0] - 1)
    return jnp.where(n > 0, s[k], jnp.ones((), x.dtype))


def sampson_parts(fa, fb, R, t):
    """(r, d) of :func:`sampson_terms` (N,) each for ``E = [t]_x R``: (N, 3), (N, 3), (3, 3), (3,)."""
    r, d = sampson_terms(fa, fb, (so3.hat(t) @ R)[None])
    return r[0], d[0]


def rotation_from_essential(E, fa, fb, inliers):
    """The rotation of ``E`` (3, 3) that puts the inliers in front of both cameras.

    ``E = U diag(1, 1, 0) V^T`` gives two rotations ``U W V^T``, ``U W^T V^T``
    (the "twisted pair") and ``t = +-u_3``; the right rotation has both depths
    of (nearly) every inlier of one sign (the sign of t is fixed later), the
    twisted one splits them. Score: |sum of depth signs| over the inliers.
    """
    U, _, Vt = jnp.linalg.svd(E)
    U = U * jnp.where(jnp.linalg.det(U) < 0, -1.0, 1.0).astype(E.dtype)
    Vt = Vt * jnp.where(jnp.linalg.det(Vt) < 0, -1.0, 1.0).astype(E.dtype)
    W = jnp.asarray([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], E.dtype)
    t = U[:, 2]
    inl = inliers.astype(E.dtype)

    def vote(R):
        rotated = fb @ R.T
        normals = jnp.cross(fa, rotated)
        depth_a = jnp.sum(jnp.cross(t, rotated) * normals, -1)
        depth_b = -jnp.sum(jnp.cross(fa, t) * normals, -1)
        return jnp.abs(jnp.sum(inl * (jnp.sign(depth_a) + jnp.sign(depth_b))))

    R1, R2 = U @ W @ Vt, U @ W.T @ Vt
    return jnp.where(vote(R1) >= vote(R2), R1, R2)


class Consensus(NamedTuple):
    """What :func:`consensus` finds for one pair (all ``stop_gradient``).

    inliers: (N,) bool, Sampson error below the threshold under ``essential``.
    normalisation: (N,) :func:`sampson_normalisation` under ``essential``.
    essential: (3, 3) the best hypothesis after local optimisation (unit Frobenius norm).
    rotation: (3, 3) its rotation (:func:`rotation_from_essential`).
    """

    inliers: jax.Array
    normalisation: jax.Array
    essential: jax.Array
    rotation: jax.Array


def consensus(fa, fb, valid, *, num_hypotheses, threshold, refinements, starts, seed=0) -> Consensus:
    """Inliers and a start rotation of one pair from a batched 8-point consensus.

    MSAC over ``num_hypotheses`` minimal samples (the 8 valid matches with the
    largest constant random keys per hypothesis: distinct, reproducible),
    then ``refinements`` rounds of local optimisation of the ``starts`` best
    (8-point on the current inliers, Sampson-normalised, kept if the score
    improves); the best after that wins.

    fa, fb: (N, 3) unit bearings; valid: (N,) bool (padding False).
    threshold: Sampson error (radians) separating inliers; the score of a
    hypothesis is ``sum_i min(e_i^2, threshold^2)`` over valid matches.
    """
    fa, fb = jax.lax.stop_gradient(fa), jax.lax.stop_gradient(fb)
    dtype = fa.dtype
    n = fa.shape[0]
    thr2 = jnp.asarray(threshold * threshold, dtype)
    phi = epipolar_rows(fa, fb)  # (N, 9)
    keys = jnp.asarray(_sample_keys(num_hypotheses, n, seed))
    keys = jnp.where(valid[None, :], keys, -1.0)
    _, idx = jax.lax.top_k(keys, SAMPLE_SIZE)  # (K, 8) distinct valid matches
    E = null_vector(phi[idx]).reshape(-1, 3, 3)
    tiny = jnp.asarray(1e-30, dtype)

    def errors(E):
        r, d = sampson_terms(fa, fb, E)
        return r * r / jnp.maximum(d, tiny), d

    def score(err2):
        return jnp.sum(jnp.where(valid, jnp.minimum(err2, thr2), 0.0), -1)

    err2, d = errors(E)  # (K, N)
    scores = score(err2)
    # Local optimisation from the best few hypotheses, not only the best: a
    # noisy minimal sample a degree off is a fixed point of its own refit
    # (it keeps only part of the inliers), and one of the next best usually
    # converges to the right one.
    _, top = jax.lax.top_k(-scores, min(starts, num_hypotheses))
    carry = (E[top], err2[top], d[top], scores[top])

    def refine(carry, _):
        E_c, err2_c, d_c, score_c = carry
        weights = (err2_c < thr2) * jax.vmap(sampson_normalisation, (0, None))(d_c, valid)
        A = jnp.einsum("mn,ni,nj->mij", weights, phi, phi)
        E_n = jnp.linalg.eigh(A)[1][:, :, 0].reshape(-1, 3, 3)
        err2_n, d_n = errors(E_n)
        score_n = score(err2_n)
        better = score_n < score_c
        pick = lambda a, b: jnp.where(better.reshape(better.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        return (pick(E_n, E_c), pick(err2_n, err2_c), pick(d_n, d_c), pick(score_n, score_c)), None

    if refinements > 0:
        carry, _ = jax.lax.scan(refine, carry, None, length=refinements)
    best = jnp.argmin(carry[3])
    E_best, err2_best, d_best = carry[0][best], carry[1][best], carry[2][best]
    inliers = valid & (err2_best < thr2)
    out = Consensus(inliers, sampson_normalisation(d_best, valid), E_best, rotation_from_essential(E_best, fa, fb, inliers))
    return jax.tree_util.tree_map(jax.lax.stop_gradient, out)


@dataclasses.dataclass(frozen=True)
class Robust:
    """Robust mode: optional consensus, then a kernel on the per-match residual, by IRLS.

    kernel: ``"huber"``, ``"cauchy"`` or ``"biweight"`` (Tukey's: zero weight
        beyond ``c = 4.685 sigma``).
    scale: residual scale sigma; ``None`` re-estimates it each round as
        1.4826 * median |r_i| (MAD) over the valid matches, floored at
        ``min_scale`` (with a consensus, the biweight's default is ``c = threshold``).
    iterations: reweighted rounds after the first solve (0 allowed).
    min_scale: floor of the estimated scale.
    hypotheses: 0 (default: the first solve is the plain one, residual
        ``r_i = t . n_i``) or the number K of 8-match samples of a consensus
        (:func:`consensus`: MSAC on the Sampson error plus
        local optimisation). With a consensus the first solve uses only its
        inliers and *starts from its rotation* (``R_init`` is not used when at
        least 8 inliers are found), and every round weights the matches by
        the kernel of their Sampson error (radians) times the factor that
        turns F2F's algebraic residual into the Sampson error (without it a
        single outlier at a large disparity dominates). 128 hypotheses find
        an all-inlier sample with probability 1 - 2e-4 at 30% outliers.
    threshold: consensus inlier threshold on the Sampson error (radians,
        about pixel error / focal length; 6e-3 = 3 px at f = 500 px).
    refinements: local-optimisation rounds of the consensus.
    starts: how many of the best hypotheses are refined (the best wins).

    ``"consensus"`` as ``solve_f2f``'s ``robust`` argument is
    ``Robust("biweight", iterations=3, hypotheses=128)``: the setting that meets
    the issue's 30%-outlier target (docs/notes/issue-4.md).

    Each round recomputes the IRLS weights ``rho'(r) / r`` (Huber
    ``min(1, k sigma / |r|)``, Cauchy ``1 / (1 + (r / (c sigma))^2)``, Tukey
    ``(1 - (r / c)^2)^2`` inside c, biweight) from the residuals of the previous round,
    rebuilds ``A`` and re-solves from the previous solution. Gradients treat
    the consensus and these weight factors as constants (``stop_gradient``):
    the derivative is that of the weighted least-squares problem at the final
    weights, which drops the kernel's ``rho''`` term. For Huber it is exact
    for matches inside the quadratic zone and ignores the down-weighted ones'
    weight change. With a consensus, no gradient reaches ``R_init``.
    """

    kernel: str = "cauchy"
    scale: float | None = None
    iterations: int = 5
    min_scale: float = 1e-5
    hypotheses: int = 0
    threshold: float = 6e-3
    refinements: int = 4
    starts: int = 8

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ValueError(f"f2f.Robust: argument 'kernel' must be one of {KERNELS}, got {self.kernel!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 0):
            raise ValueError(f"f2f.Robust: argument 'iterations' must be an integer >= 0, got {self.iterations!r}")
        if self.scale is not None and not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"f2f.Robust: argument 'scale' must be None or finite and > 0, got {self.scale!r}")
        if not (np.isfinite(self.min_scale) and self.min_scale > 0):
            raise ValueError(f"f2f.Robust: argument 'min_scale' must be finite and > 0, got {self.min_scale!r}")
        for name in ("hypotheses", "refinements"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"f2f.Robust: argument '{name}' must be an integer >= 0, got {value!r}")
        if not (isinstance(self.starts, int) and self.starts >= 1):
            raise ValueError(f"f2f.Robust: argument 'starts' must be an integer >= 1, got {self.starts!r}")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"f2f.Robust: argument 'threshold' must be finite and > 0, got {self.threshold!r}")


def as_robust(robust) -> Robust | None:
    """``solve_f2f``'s ``robust`` argument as a :class:`Robust` (or None); ValueError naming it otherwise."""
    if robust is None or isinstance(robust, Robust):
        return robust
    if robust == "consensus":
        return CONSENSUS
    if isinstance(robust, str) and robust in KERNELS:
        return Robust(kernel=robust)
    raise ValueError(
        f"f2f.solve_f2f: argument 'robust' must be None, 'huber', 'cauchy', 'biweight', 'consensus' or a Robust, got {robust!r}"
    )


CONSENSUS = Robust("biweight", iterations=3, hypotheses=128)


def robust_factors(r, valid, robust: Robust, default_scale=None):
    """IRLS weight factors ``rho'(r) / r`` (N,), zero for invalid matches (no gradient).

    The scale is ``robust.scale``, else ``default_scale`` for the biweight (if given), else MAD.
    """
    r = jax.lax.stop_gradient(r)
    if robust.scale is None and default_scale is not None and robust.kernel == "biweight":
        sigma = jnp.asarray(default_scale, r.dtype)
    elif robust.scale is None:
        sigma = MAD_TO_SIGMA * masked_median(jnp.abs(r), valid)
        sigma = jnp.maximum(sigma, jnp.asarray(robust.min_scale, r.dtype))
    else:
        sigma = jnp.asarray(robust.scale, r.dtype)
    c = KERNEL_CONSTANT[robust.kernel] * sigma
    if robust.kernel == "huber":
        a = jnp.abs(r)
        factor = jnp.where(a > c, c / jnp.where(a > c, a, c), jnp.ones_like(r))
    elif robust.kernel == "biweight":
        factor = jnp.where(jnp.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, jnp.zeros_like(r))
    else:
        factor = 1.0 / (1.0 + (r / c) ** 2)
    return jax.lax.stop_gradient(jnp.where(valid, factor, jnp.zeros_like(r)))


def robust_rounds(fa, fb, w, valid, R0, robust: Robust, *, adjoint, max_steps, rtol, atol):
    """The robust solve of one pair: optional consensus, then ``robust.iterations + 1`` LM rounds.

    fa, fb: (N, 3) unit bearings; w: (N,) weights (0 where not ``valid``); valid: (N,)
    bool; R0: (3, 3) start rotation -> (R (3, 3), t (3,), ok () bool of the last
    round, steps () int32 summed over rounds, w_final (N,) the last round's weights).
    Round 0 solves on the consensus inliers (all matches without a consensus),
    rounds 1..K reweight from the previous round's solution. A scan keeps one
    copy of the LM solve in the program (compile time grows with copies).
    """
    dtype = fa.dtype
    y0 = jnp.zeros(5, dtype)
    if robust.hypotheses > 0:
        # Consensus first (inliers and a rotation, independent of the start),
        # then reweighting on the Sampson error.
        found = consensus(
            fa, fb, valid, num_hypotheses=robust.hypotheses, threshold=robust.threshold,
            refinements=robust.refinements, starts=robust.starts,
        )
        first = found.inliers.astype(dtype) * found.normalisation
        R0 = jnp.where(jnp.sum(found.inliers) >= SAMPLE_MIN, found.rotation, R0)
        # The biweight's c is the consensus threshold unless a scale is given.
        biweight_scale = robust.threshold / KERNEL_CONSTANT["biweight"]

        def factors_fn(R_prev, t_prev):
            r, d = sampson_parts(fa, fb, R_prev, t_prev)
            normalisation = sampson_normalisation(d, valid)
            sampson_error = jnp.abs(r) * jnp.sqrt(normalisation)
            factors = robust_factors(sampson_error, valid, robust, default_scale=biweight_scale)
            return jax.lax.stop_gradient(factors * normalisation)
    else:
        first = jnp.ones_like(w)

        def factors_fn(R_prev, t_prev):
            return robust_factors(_cost.match_residuals(fa, fb, R_prev, t_prev), valid, robust)

    def round_(carry, k):
        R_prev, t_prev, _, steps_prev, _ = carry
        factors = factors_fn(R_prev, t_prev)
        factors = jnp.where(k == 0, first, factors)
        w_k = w * factors
        A_k = _cost.normalised_moment(_cost.epipolar_moment(fa, fb, w_k), w_k)
        R_k, t_k, ok_k, steps_k = _solver.lm_solve(A_k, R_prev, y0, adjoint, max_steps, rtol, atol)
        return (R_k, t_k, ok_k, steps_prev + steps_k, w_k), None

    t_start = jnp.zeros(3, dtype).at[2].set(1.0)
    init = (R0, t_start, jnp.asarray(False), jnp.zeros((), jnp.int32), w)
    (R, t, ok, steps, w_final), _ = jax.lax.scan(round_, init, jnp.arange(robust.iterations + 1))
    return R, t, ok, steps, w_final
