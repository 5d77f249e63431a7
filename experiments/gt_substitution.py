"""The paper's table "gt test": Simple-Mono-VO with the ground-truth rotation or translation put in.

Each pair's pose-network motion keeps its translation and takes the ground truth's rotation
(or the reverse); the chained trajectories show where the larger margin lies.

    python experiments/gt_substitution.py
    python experiments/gt_substitution.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import time

import _common
import paper_numbers

from raumvo_jax import odometry
from raumvo_jax.geometry import se3

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": ["09", "10"],
    "run": {"which": "simple_mono_vo", "mode": "pose_net"},
    "rows": {"Simple-Mono-VO": None, "Ground-truth translation": "translation", "Ground-truth rotation": "rotation"},
}


def main(argv=None, config=CONFIG) -> dict:
    started = time.time()
    args = _common.parse_args("gt_substitution", __doc__.splitlines()[0], config, argv)
    setup = _common.prepare(args, config, kitti_sequences=config["kitti_sequences"])
    results = _common.run_modes(setup, {"Simple-Mono-VO": config["run"]})["Simple-Mono-VO"].results
    trajectories = {}
    for label, part in config["rows"].items():
        trajectories[label] = {}
        for name, res in results.items():
            if part is None:
                trajectories[label][name] = res.T_w_cam
                continue
            gt = setup.ground_truth[name]
            T_rel_gt = se3.relative_consecutive(gt[: res.T_w_cam.shape[0]])
            trajectories[label][name] = odometry.chain(odometry.substitute_ground_truth(res.T_rel, T_rel_gt, part))
    scores = {label: _common.score(setup, tr) for label, tr in trajectories.items()}
    printed = {label: label for label in config["rows"]}
    paths = _common.write_scores_table(setup, "gt_substitution", "Ground truth substituted into Simple-Mono-VO", scores,
                                       config["rows"], paper_numbers.TABLE_GT_TEST, printed)
    paths += _common.plot_trajectories(setup, trajectories, "gt_substitution")
    paths.append(_common.write_json(setup.out, "gt_substitution", {"scores": scores}))
    _common.report("gt_substitution", paths, started)
    return {"scores": scores, "paths": paths}


if __name__ == "__main__":
    _common.run_script(main)
