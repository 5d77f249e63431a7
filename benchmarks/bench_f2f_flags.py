"""How often F2F's flags tell the truth on the hard cases: pure rotation, tiny baselines, planes.

For each case (256 scenes, N = 200, start 3 degrees off the truth; float32 and float64) it counts
the pairs with ``rotation_valid``, ``translation_valid`` (= ``success``), a negative or > 1
``eigenvalue_ratio``, a rotation more than 0.1 degree off and, among the pairs flagged
``translation_valid``, a translation direction more than 5 degrees off (up to sign), and among
those flagged ``rotation_valid`` a rotation more than 1 degree off. A
general-motion case is the control. Prints one line per case and ends with one JSON line.

    PYTHONPATH=. python benchmarks/bench_f2f_flags.py [--scenes 256] [--points 200]
"""

import argparse
import json

import jax
import numpy as np

from raumvo_jax import f2f
from raumvo_jax.f2f.synthetic import make_two_view_scenes, perturb_rotation, rotation_error_deg

CASES = {
    "rotation 0 px": dict(motion="rotation"),
    "rotation 0.5 px": dict(motion="rotation", noise_px=0.5),
    "rotation 1 px": dict(motion="rotation", noise_px=1.0),
    "baseline 1 cm 0 px": dict(translation_norm=0.01),
    "baseline 1 cm 1 px": dict(translation_norm=0.01, noise_px=1.0),
    "baseline 1 mm 0 px": dict(translation_norm=0.001),
    "plane 0 px": dict(structure="plane"),
    "plane 1 px": dict(structure="plane", noise_px=1.0),
    "general 1 px": dict(noise_px=1.0),
}


def _translation_error_deg(t_est, t_gt):
    t_gt = t_gt / np.maximum(np.linalg.norm(t_gt, axis=-1, keepdims=True), 1e-300)
    cos = np.abs(np.sum(np.asarray(t_est, np.float64) * t_gt, -1))
    return np.rad2deg(np.arccos(np.clip(cos, 0.0, 1.0)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=256)
    parser.add_argument("--points", type=int, default=200)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)
    rows = []
    for name, kw in CASES.items():
        sc = make_two_view_scenes(args.scenes, args.points, rng=np.random.default_rng(0), **kw)
        R0 = perturb_rotation(sc.R_a_b, 3.0, np.random.default_rng(1))
        for dtype in (np.float32, np.float64):
            fa = f2f.bearings_from_matches(sc.keypoints_a.astype(dtype), sc.K.astype(dtype))
            fb = f2f.bearings_from_matches(sc.keypoints_b.astype(dtype), sc.K.astype(dtype))
            res = jax.device_get(f2f.solve_f2f(fa, fb, R0.astype(dtype)))
            ratio = np.asarray(res.eigenvalue_ratio)
            tv = np.asarray(res.translation_valid)
            row = dict(
                case=name, dtype=np.dtype(dtype).name, pairs=args.scenes,
                rotation_valid=int(np.sum(res.rotation_valid)), translation_valid=int(np.sum(tv)),
                success=int(np.sum(res.success)), ratio_negative=int(np.sum(ratio < 0)),
                ratio_above_1=int(np.sum(ratio > 1)),
                rotation_off_01deg=int(np.sum(rotation_error_deg(res.rotation, sc.R_a_b) > 0.1)),
                valid_rotation_off_1deg=int(np.sum(np.asarray(res.rotation_valid) & (rotation_error_deg(res.rotation, sc.R_a_b) > 1.0))),
                valid_translation_off_5deg=int(np.sum(tv & (_translation_error_deg(res.translation, sc.t_a_b) > 5.0))),
                ratio_median=float(np.median(ratio)),
            )
            rows.append(row)
            print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
