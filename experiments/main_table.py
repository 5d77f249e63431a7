"""The paper's Table 1 ("Odometry quantitative evaluation"): our Simple-Mono-VO and RAUM-VO.

Simple-Mono-VO is the phase-1 network's own poses (mode ``pose_net``); RAUM-VO is the
phase-2 network with F2F's rotation (mode ``raumvo``, F2F started from the network's
rotation). On KITTI (``--kitti ROOT --checkpoint CKPT``) the peers' published numbers are
printed beside ours; on the synthetic world (the default) they are printed as a separate
block, for the table's shape only.

    python experiments/main_table.py                      # synthetic world, small model
    python experiments/main_table.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import time

import _common
import paper_numbers

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": paper_numbers.SEQUENCES,     # Table 1: 00-10
    "runs": {
        "Simple-Mono-VO": {"which": "simple_mono_vo", "mode": "pose_net"},
        "RAUM-VO": {"which": "raumvo", "mode": "raumvo", "f2f_init": "pose_net"},
    },
    "peers": {"ORB-SLAM2 (w/o LC)": "ORB-SLAM2 (w/o LC)", "VISO2": "VISO2", "SfM-Learner": "SfM-Learner",
              "SC-SfMLearner": "SC-SfMLearner", "Simple-Mono-VO": "Simple-Mono-VO", "DF-VO (Mono)": "DF-VO (Mono)",
              "RAUM-VO": "RAUM-VO"},
}


def main(argv=None, config=CONFIG) -> dict:
    started = time.time()
    args = _common.parse_args("main_table", __doc__.splitlines()[0], config, argv)
    setup = _common.prepare(args, config, kitti_sequences=config["kitti_sequences"])
    results = _common.run_modes(setup, config["runs"])
    scores = _common.score_runs(setup, results)
    columns = _common.columns_for(setup)
    rows = [r for label in config["runs"] for r in _common.rows_from_evaluation(label, scores[label], columns)]
    inline, block = _common.paper_rows_for(setup, paper_numbers.TABLE_MAIN, config["peers"])
    title = "Odometry, " + ("synthetic world" if setup.synthetic else "KITTI") + " (7-DoF alignment)"
    paths = _common.write_table(setup.out, "main_table", title, columns, rows + inline, block=block)
    paths += _common.plot_trajectories(setup, {label: {k: r.T_w_cam for k, r in res.items()}
                                               for label, res in results.items()}, "main_table")
    paths.append(_common.write_json(setup.out, "main_table", {"scores": scores, "runs": config["runs"],
                                                             "fallbacks": _common.fallbacks(results)}))
    _common.report("main_table", paths, started)
    return {"scores": scores, "paths": paths}


if __name__ == "__main__":
    main()
