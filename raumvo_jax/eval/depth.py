"""Depth against ground truth: Eigen et al.'s seven errors as Monodepth2 computes them.

Public API
----------
- :data:`DEPTH_ERRORS` ``("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")``,
  :data:`SCALINGS`, :data:`CROPS`
- :func:`depth_errors` ``(gt, pred, *, min_depth=1e-3, max_depth=80.0, scaling="median",
  crop=None) -> dict``: ``gt`` and ``pred`` (N, H, W) or (H, W) metres
- :func:`crop_mask` ``(height, width, crop) -> (H, W) bool``
- :func:`resize_depth` ``(depth (h, w), size (W, H)) -> (H, W)``: a prediction brought to the
  ground truth's size as Monodepth2 does (its disparity resized, then inverted)
- :func:`predict_depths` ``(predict_depth, frames, *, batch_size=8, progress=False)``: batched
  network depths, one (h, w) map per frame
- :func:`sequence_depth_errors` ``(predictions, gt_depths, ...) -> {scaling: dict}``: a sequence's
  errors from its predictions, streamed (generators welcome)
- :func:`evaluate_depth_sequence` ``(predict_depth, frames, gt_depths, ...) -> dict``: one call
  for reports: the network run over a sequence, ``{scaling: depth_errors-dict}``
- :func:`disparity_image` ``(disparity (H, W)) -> (H, W, 3) uint8``: Monodepth2's magma picture
- :func:`depth_strip` ``(image, predicted, ground_truth, *, point_radius=0) -> (3H, W, 3) uint8``:
  the frame above the predicted and the ground-truth disparity on one colour scale (dense
  ground truth, or sparse LiDAR points drawn ``point_radius`` pixels wide)
- :func:`format_depth_table` ``({sequence: {scaling: dict}}) -> str``: a markdown table

Protocol (Monodepth2's ``evaluate_depth.py``; Eigen, Puhrsch and Fergus, NIPS 2014)
-----------------------------------------------------------------------------------
Per image: the pixels with ground truth in the open interval ``(min_depth, max_depth)`` (and
inside the crop) are kept; ground truth 0 means none (the synthetic world's sky). The prediction
is multiplied by the image's scale ``s`` and clipped to ``[min_depth, max_depth]``. With ``d``
the ground truth and ``p`` the scaled prediction over the kept pixels::

    abs_rel  = mean(|d - p| / d)          sq_rel   = mean((d - p)^2 / d)
    rmse     = sqrt(mean((d - p)^2))      rmse_log = sqrt(mean((log d - log p)^2))
    a_k      = mean(max(d / p, p / d) < 1.25^k),  k = 1, 2, 3

Each error is then the plain MEAN OVER IMAGES of the per-image values (Monodepth2's
``np.array(errors).mean(0)``), not a mean over all pixels of the sequence.

Scalings: ``"median"``: ``s_i = r_i = median(d_i) / median(p_i)`` per image (Monodepth2's
monocular protocol); ``"sequence_median"``: one scale for every image of the sequence, the
median over images of the per-image ratios, ``s = median_i r_i`` (the number Monodepth2 prints
as ``Scaling ratios | med``). Using one scale measures what SC-SfMLearner (Bian et al.,
NeurIPS 2019, "Unsupervised Scale-consistent Depth and Ego-motion Learning from Monocular
Video") calls scale consistency: a network whose depth drifts in scale from frame to frame
scores worse than with per-image scaling. ``"none"``: ``s = 1`` (metric depth). Every result
records the applied ``scales`` per image and, for any scaling, the per-image ratios' median
``scale_median`` and Monodepth2's spread ``scale_std = std(r_i / median_i r_i)``.

Crops (fractions of the ground truth's height H and width W, truncated to int as
``np.int32`` does, rows ``[y0, y1)`` and columns ``[x0, x1)``): ``"garg"`` (Garg et al.,
ECCV 2016; Monodepth2's ``evaluate_depth.py`` for the Eigen split) rows 0.40810811 H ..
0.99189189 H, columns 0.03594771 W .. 0.96405229 W; ``"eigen"`` (Eigen et al. 2014, as
Monodepth's ``evaluate_kitti.py --eigen_crop``) rows 0.3324324 H .. 0.91351351 H, columns
0.0359477 W .. 0.96405229 W.

An image without any kept pixel (it sees only sky, or the crop leaves nothing) has no errors:
it is skipped and its index listed in ``skipped``; if every image is skipped the call raises.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["DEPTH_ERRORS", "SCALINGS", "CROPS", "depth_errors", "crop_mask", "resize_depth", "predict_depths",
           "sequence_depth_errors", "evaluate_depth_sequence", "disparity_image", "depth_strip", "format_depth_table"]

DEPTH_ERRORS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
SCALINGS = ("median", "sequence_median", "none")

# (y0, y1, x0, x1) as fractions of (H, H, W, W)
_CROP_FRACTIONS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}
CROPS = tuple(_CROP_FRACTIONS)


def crop_mask(height: int, width: int, crop: str | None) -> np.ndarray:
    """(H, W) bool: True inside the ``crop`` (``"garg"``, ``"eigen"``) or everywhere for None."""
    mask = np.zeros((int(height), int(width)), bool)
    if crop is None:
        mask[:] = True
        return mask
    if crop not in _CROP_FRACTIONS:
        raise ValueError(f"depth: 'crop' must be one of {CROPS} or None, got {crop!r}")
    fy0, fy1, fx0, fx1 = _CROP_FRACTIONS[crop]
    y0, y1, x0, x1 = np.array([fy0 * height, fy1 * height, fx0 * width, fx1 * width]).astype(np.int32)
    mask[y0:y1, x0:x1] = True
    return mask


def _check_options(min_depth, max_depth, scaling, crop) -> None:
    if not (np.isfinite(min_depth) and np.isfinite(max_depth) and 0 < min_depth < max_depth):
        raise ValueError(f"depth: need 0 < min_depth < max_depth (finite), got min_depth={min_depth}, "
                         f"max_depth={max_depth}")
    if scaling not in SCALINGS:
        raise ValueError(f"depth: 'scaling' must be one of {SCALINGS}, got {scaling!r}")
    if crop is not None and crop not in _CROP_FRACTIONS:
        raise ValueError(f"depth: 'crop' must be one of {CROPS} or None, got {crop!r}")


def _kept(gt: np.ndarray, pred: np.ndarray, index: int, min_depth: float, max_depth: float, crop):
    """The kept pixels of one image as float64 vectors ``(d, p)``; checks finiteness."""
    if not np.all(np.isfinite(pred)):
        raise ValueError(f"depth: prediction {index} has {int(np.sum(~np.isfinite(pred)))} non-finite values")
    if np.any(np.isnan(gt)):
        raise ValueError(f"depth: ground truth {index} has NaN values (use 0 for 'no ground truth')")
    mask = (gt > min_depth) & (gt < max_depth) & crop_mask(gt.shape[0], gt.shape[1], crop)
    return gt[mask].astype(np.float64), pred[mask].astype(np.float64)


def _image_errors(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The seven errors (in :data:`DEPTH_ERRORS` order) of kept pixels ``d`` and scaled, clipped ``p``."""
    thresh = np.maximum(d / p, p / d)
    err = d - p
    return np.array([np.mean(np.abs(err) / d), np.mean(err ** 2 / d), np.sqrt(np.mean(err ** 2)),
                     np.sqrt(np.mean((np.log(d) - np.log(p)) ** 2)),
                     np.mean(thresh < 1.25), np.mean(thresh < 1.25 ** 2), np.mean(thresh < 1.25 ** 3)])


def _errors_from_kept(kept: list, skipped: list, *, min_depth: float, max_depth: float, scaling: str) -> dict:
    """Scale, clip and average the per-image errors of ``kept = [(index, d_i, p_i), ...]`` (module docstring)."""
    if not kept:
        raise ValueError(f"depth: no image has ground truth in ({min_depth:g}, {max_depth:g}) m "
                         f"({len(skipped)} image(s), all without valid ground truth)")
    ratios = []
    for i, d, p in kept:
        mp = np.median(p)
        if not mp > 0:
            raise ValueError(f"depth: prediction of image {i} has median {mp:g} m over its ground-truth pixels; "
                             "depths must be > 0")
        ratios.append(np.median(d) / mp)
    ratios = np.asarray(ratios)
    med = float(np.median(ratios))
    if scaling == "median":
        scales = ratios
    elif scaling == "sequence_median":
        scales = np.full(len(kept), med)
    else:
        scales = np.ones(len(kept))
    per_image = np.stack([_image_errors(d, np.clip(p * s, min_depth, max_depth))
                          for (_, d, p), s in zip(kept, scales)])
    mean = per_image.mean(axis=0)
    out = {name: float(v) for name, v in zip(DEPTH_ERRORS, mean)}
    out.update(scaling=scaling, scales=[float(s) for s in scales], scale_median=med,
               scale_std=float(np.std(ratios / med)), num_images=len(kept), images=[i for i, _, _ in kept],
               num_pixels=int(sum(len(d) for _, d, _ in kept)), skipped=list(skipped),
               min_depth=float(min_depth), max_depth=float(max_depth))
    return out


def depth_errors(gt, pred, *, min_depth: float = 1e-3, max_depth: float = 80.0, scaling: str = "median",
                 crop: str | None = None) -> dict:
    """Eigen et al.'s seven errors of predicted against ground-truth depth (module docstring).

    gt, pred: (N, H, W) or (H, W) metres, same shape (bring a prediction to the ground truth's
    size first with :func:`resize_depth`); gt 0 (or outside ``(min_depth, max_depth)``) = no
    ground truth. scaling: ``"median"`` | ``"sequence_median"`` | ``"none"``; crop: ``"garg"`` |
    ``"eigen"`` | None. Returns a dict: the seven errors (``abs_rel``, ``sq_rel``, ``rmse`` (m),
    ``rmse_log``, ``a1``, ``a2``, ``a3``; means over images), ``images`` (indices of the images used),
    ``scales`` (the factor applied to each of them), ``scale_median``, ``scale_std``, ``num_images``,
    ``num_pixels``, ``skipped`` (indices of images without ground truth), ``scaling``,
    ``min_depth``, ``max_depth``. Raises a one-line
    ``ValueError`` on shapes that differ, non-finite predictions, NaN ground truth, a prediction
    whose median is not positive, or ground truth with no valid pixel at all.
    """
    _check_options(min_depth, max_depth, scaling, crop)
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"depth: ground truth {gt.shape} and prediction {pred.shape} differ in shape "
                         "(resize the prediction to the ground truth's size first)")
    if gt.ndim == 2:
        gt, pred = gt[None], pred[None]
    if gt.ndim != 3 or gt.shape[0] == 0:
        raise ValueError(f"depth: expected (N, H, W) or (H, W) depth maps, got shape {gt.shape}")
    kept, skipped = [], []
    for i in range(gt.shape[0]):
        d, p = _kept(gt[i], pred[i], i, min_depth, max_depth, crop)
        if d.size:
            kept.append((i, d, p))
        else:
            skipped.append(i)
    return _errors_from_kept(kept, skipped, min_depth=min_depth, max_depth=max_depth, scaling=scaling)


def resize_depth(depth, size) -> np.ndarray:
    """(h, w) depth -> (H, W) float32 at ``size = (W, H)``: the disparity ``1 / depth`` resized
    bilinearly (``cv2.resize``'s default, as Monodepth2 resizes its disparity to the ground truth),
    then inverted. ``depth`` must be finite and > 0."""
    import cv2

    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ValueError(f"resize_depth: expected an (h, w) depth map, got shape {depth.shape}")
    if not (np.all(np.isfinite(depth)) and np.all(depth > 0)):
        raise ValueError("resize_depth: depth must be finite and > 0 everywhere")
    W, H = int(size[0]), int(size[1])
    if depth.shape == (H, W):
        return depth
    return 1.0 / cv2.resize(1.0 / depth, (W, H), interpolation=cv2.INTER_LINEAR)


def predict_depths(predict_depth: Callable, frames: Iterable, *, batch_size: int = 8, progress: bool = False,
                   total: int | None = None):
    """Yield one (h, w) float32 depth map per frame, the network run on batches of ``batch_size``.

    predict_depth: (B, h, w, 3) float32 -> (B, h, w, 1) metres (``Model.predict_depth``);
    frames: iterable of (h, w, 3) float32 images in [0, 1] at the network's size (a generator
    is fine: at most one batch is held). ``progress`` shows a bar (``total`` frames if known).
    """
    if not (isinstance(batch_size, (int, np.integer)) and batch_size >= 1):
        raise ValueError(f"predict_depths: 'batch_size' must be a positive integer, got {batch_size!r}")
    return _predict_batches(predict_depth, frames, int(batch_size), progress, total)


def _predict_batches(predict_depth, frames, batch_size, progress, total):
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="depth", unit="frame", leave=False)

    def run(batch):
        depth = np.asarray(predict_depth(np.stack(batch).astype(np.float32, copy=False)))
        if depth.shape[0] != len(batch) or depth.ndim != 4 or depth.shape[3] != 1:
            raise ValueError(f"predict_depths: predict_depth returned shape {depth.shape} for {len(batch)} frames, "
                             "expected (B, h, w, 1)")
        if bar is not None:
            bar.update(len(batch))
        return depth[..., 0]

    try:
        batch = []
        for frame in frames:
            batch.append(np.asarray(frame))
            if len(batch) == batch_size:
                yield from run(batch)
                batch = []
        if batch:
            yield from run(batch)
    finally:
        if bar is not None:
            bar.close()


def sequence_depth_errors(predictions: Iterable, gt_depths: Iterable, *, scalings=("median", "sequence_median"),
                          min_depth: float = 1e-3, max_depth: float = 80.0, crop: str | None = None) -> dict:
    """The depth errors of one sequence from its predictions: ``{scaling: dict of depth_errors}``.

    predictions: one (h, w) depth map (metres, > 0) per frame; gt_depths: the (H, W) ground
    truths in the same order (0 = none; any size: each prediction is brought to its ground
    truth's size with :func:`resize_depth`). Both may be generators: only the kept pixels are
    held, and every scaling is computed from the same pass. Raises a one-line ``ValueError``
    when the two do not have the same number of items, or for the errors :func:`depth_errors`
    raises.
    """
    for scaling in scalings:
        _check_options(min_depth, max_depth, scaling, crop)
    kept, skipped = [], []
    gt_iter = iter(gt_depths)
    n = 0
    for n, depth in enumerate(predictions, start=1):
        gt = next(gt_iter, None)
        if gt is None:
            raise ValueError(f"depth: {n - 1} ground-truth depth maps for more frames")
        gt = np.asarray(gt)
        if gt.ndim != 2:
            raise ValueError(f"depth: ground truth {n - 1} has shape {gt.shape}, expected (H, W)")
        d, p = _kept(gt, resize_depth(depth, (gt.shape[1], gt.shape[0])), n - 1, min_depth, max_depth, crop)
        if d.size:
            kept.append((n - 1, d, p))
        else:
            skipped.append(n - 1)
    if next(gt_iter, None) is not None:
        raise ValueError(f"depth: more ground-truth depth maps than the {n} frames")
    return {s: _errors_from_kept(kept, skipped, min_depth=min_depth, max_depth=max_depth, scaling=s)
            for s in scalings}


def evaluate_depth_sequence(predict_depth: Callable, frames: Iterable, gt_depths: Iterable, *, batch_size: int = 8,
                            scalings=("median", "sequence_median"), min_depth: float = 1e-3,
                            max_depth: float = 80.0, crop: str | None = None, progress: bool = False,
                            total: int | None = None) -> dict:
    """One call for reports: run the network over a sequence and score its depth.

    predict_depth: (B, h, w, 3) -> (B, h, w, 1) metres (``Model.predict_depth``); frames: the
    sequence's (h, w, 3) float32 images in [0, 1] at the network's size; gt_depths: its (H, W)
    ground-truth depths in metres, one per frame (0 = none). Returns
    ``{scaling: dict of depth_errors}`` (:func:`sequence_depth_errors` of
    :func:`predict_depths`); the network runs once for all ``scalings``.
    """
    for scaling in scalings:  # refuse bad options before the network runs
        _check_options(min_depth, max_depth, scaling, crop)
    predictions = predict_depths(predict_depth, frames, batch_size=batch_size, progress=progress, total=total)
    return sequence_depth_errors(predictions, gt_depths, scalings=scalings, min_depth=min_depth,
                                 max_depth=max_depth, crop=crop)


def disparity_image(disparity, *, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) uint8 RGB, colour-mapped with magma as Monodepth2's
    ``test_simple.py`` does: normalised from ``vmin`` (default: the minimum) to ``vmax`` (default:
    the 95th percentile, so a few near pixels do not wash the map out), values above ``vmax``
    saturate, ``(rgb * 255).astype(uint8)``. Give both to draw several maps on one scale."""
    from matplotlib import colormaps

    disparity = np.asarray(disparity, np.float64)
    if disparity.ndim != 2 or not np.all(np.isfinite(disparity)):
        raise ValueError(f"disparity_image: expected a finite (H, W) disparity, got shape {disparity.shape}")
    lo = float(disparity.min()) if vmin is None else float(vmin)
    hi = float(np.percentile(disparity, 95)) if vmax is None else float(vmax)
    unit = np.clip((disparity - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(disparity)
    return (colormaps["magma"](unit)[..., :3] * 255).astype(np.uint8)


def depth_strip(image, predicted, ground_truth, *, min_depth: float = 1e-3, max_depth: float = 80.0,
                point_radius: int = 0) -> np.ndarray:
    """(3H, W, 3) uint8: the input frame above the predicted and the ground-truth disparity.

    image: (H, W, 3) uint8 RGB; predicted: (h, w) depth in metres (the network's scale;
    brought to (H, W) as the depth errors do, :func:`resize_depth`); ground_truth: (H, W)
    metres, 0 = none (the synthetic world's sky, or every pixel without a LiDAR point). The
    prediction is multiplied by its median ratio median(gt) / median(pred) over the pixels with
    ground truth in (min_depth, max_depth) (Monodepth2's per-image scaling), so that both
    disparities (1 / depth, 1/m) share one colour scale (:func:`disparity_image` from 0 to the
    95th percentile of both): pixels without ground truth are 0 (black). point_radius: each
    ground-truth pixel drawn as a (2r + 1)-pixel square, the nearest point on top (a grey
    dilation of the disparity), so that a sparse LiDAR scan reads as points; 0 draws pixels as
    they are (dense ground truth).
    """
    import cv2

    image = np.asarray(image)
    gt = np.asarray(ground_truth, np.float64)
    H, W = gt.shape
    if image.shape != (H, W, 3) or image.dtype != np.uint8:
        raise ValueError(f"depth_strip: expected a ({H}, {W}, 3) uint8 image, got {image.shape} {image.dtype}")
    if not (isinstance(point_radius, (int, np.integer)) and point_radius >= 0):
        raise ValueError(f"depth_strip: 'point_radius' must be an integer >= 0, got {point_radius!r}")
    pred = np.asarray(resize_depth(predicted, (W, H)), np.float64)
    valid = (gt > min_depth) & (gt < max_depth)
    if not valid.any():
        raise ValueError("depth_strip: the frame has no ground-truth depth in "
                         f"({min_depth:g}, {max_depth:g}) m")
    scale = np.median(gt[valid]) / np.median(pred[valid])
    pred_disp = 1.0 / (scale * pred)
    gt_disp = np.where(gt > 0, 1.0 / np.where(gt > 0, gt, 1.0), 0.0)
    vmax = float(np.percentile(np.concatenate([pred_disp.ravel(), gt_disp[gt > 0]]), 95))
    if point_radius:
        gt_disp = cv2.dilate(gt_disp, np.ones((2 * point_radius + 1,) * 2, np.uint8))
    return np.concatenate([image, disparity_image(pred_disp, vmin=0.0, vmax=vmax),
                           disparity_image(gt_disp, vmin=0.0, vmax=vmax)], axis=0)


def format_depth_table(sequences: dict) -> str:
    """Markdown table of ``{sequence: {scaling: dict of depth_errors}}``: one row per sequence and
    scaling; the seven errors, the per-image ratios' median and spread, images used (3 decimals,
    as Monodepth2 prints)."""
    head = "| sequence | scaling | " + " | ".join(DEPTH_ERRORS) + " | scale (median) | scale std | images |"
    rule = "| --- | --- |" + " ---: |" * (len(DEPTH_ERRORS) + 3)
    rows = []
    for name, by_scaling in sequences.items():
        for scaling, e in by_scaling.items():
            cells = [f"{e[k]:.3f}" for k in DEPTH_ERRORS] + [f"{e['scale_median']:.3f}", f"{e['scale_std']:.3f}",
                                                            str(e["num_images"])]
            rows.append(f"| {name} | {scaling} | " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows]) + "\n"
