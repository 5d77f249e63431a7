"""The paper's table "PnP vs Pose Network": pose network, PnP, F2F + PnP, F2F + pose network.

All four use the Simple-Mono-VO (phase-1) networks, as the paper's table does: PnP with
RANSAC on the matches back-projected through the depth network, F2F's rotation with PnP's
translation, and F2F's rotation with the pose network's translation (RAUM-VO without the
rotation loss).

    python experiments/pnp_vs_posenet.py
    python experiments/pnp_vs_posenet.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import time

import _common
import paper_numbers

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": paper_numbers.SEQUENCES,
    "runs": {
        "Pose network (Simple-Mono-VO)": {"which": "simple_mono_vo", "mode": "pose_net"},
        "PnP": {"which": "simple_mono_vo", "mode": "pnp"},
        "F2F rotation, PnP translation": {"which": "simple_mono_vo", "mode": "f2f_pnp"},
        "F2F rotation, pose-network translation": {"which": "simple_mono_vo", "mode": "raumvo"},
    },
    "paper_rows": {"pose_net": "Pose network (Simple-Mono-VO)", "pnp": "PnP", "f2f_pnp": "F2F rotation, PnP translation",
                   "raumvo": "F2F rotation, pose-network translation"},
}


def main(argv=None, config=CONFIG) -> dict:
    started = time.time()
    args = _common.parse_args("pnp_vs_posenet", __doc__.splitlines()[0], config, argv)
    setup = _common.prepare(args, config, kitti_sequences=config["kitti_sequences"])
    results = _common.run_modes(setup, config["runs"])
    scores = _common.score_runs(setup, results)
    columns = _common.columns_for(setup)
    rows = [r for label in config["runs"] for r in _common.rows_from_evaluation(label, scores[label], columns)]
    inline, block = _common.paper_rows_for(setup, paper_numbers.TABLE_PNP, config["paper_rows"])
    paths = _common.write_table(setup.out, "pnp_vs_posenet", "PnP vs pose network", columns, rows + inline, block=block)
    paths += _common.plot_trajectories(setup, {label: {k: r.T_w_cam for k, r in res.items()}
                                               for label, res in results.items()}, "pnp_vs_posenet")
    paths.append(_common.write_json(setup.out, "pnp_vs_posenet",
                                    {"scores": scores, "fallbacks": _common.fallbacks(results)}))
    _common.report("pnp_vs_posenet", paths, started)
    return {"scores": scores, "paths": paths}


if __name__ == "__main__":
    main()
