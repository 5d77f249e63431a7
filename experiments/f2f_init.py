"""The paper's table "F2F solver initialization": F2F started from identity, constant motion, the pose network.

All three use the RAUM-VO network's translation; only the Levenberg-Marquardt start of the
F2F rotation changes. A second table gives F2F's failures (pose-network fallbacks) and its
mean number of steps for each start.

    python experiments/f2f_init.py
    python experiments/f2f_init.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import numpy as np

import _common
import paper_numbers

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": paper_numbers.SEQUENCES,
    "runs": {
        "Identity": {"which": "raumvo", "mode": "raumvo", "f2f_init": "identity"},
        "Constant motion": {"which": "raumvo", "mode": "raumvo", "f2f_init": "constant"},
        "Pose network (RAUM-VO)": {"which": "raumvo", "mode": "raumvo", "f2f_init": "pose_net"},
    },
    "paper_rows": {"identity": "Identity", "constant": "Constant motion", "pose_net": "Pose network (RAUM-VO)"},
}


def solver_table(setup, results) -> list[str]:
    """How often each start failed (fell back to the network) and how long the solves took."""
    diag_rows = []
    for label, per_seq in results.items():
        for metric, fn in (("f2f_failed_pct", lambda d: 100.0 * np.mean(~d.f2f_success)),
                           ("f2f_mean_steps", lambda d: float(np.mean(d.f2f_steps)))):
            row = {"method": label, "metric": metric, "source": "ours"}
            for name, res in per_seq.items():
                row[name] = fn(res.diagnostics)
            diag_rows.append(row)
    return _common.write_table(setup.out, "f2f_init_solver", "F2F failures and steps per start",
                               list(setup.sequences), diag_rows)


def main(argv=None, config=CONFIG) -> dict:
    return _common.run_table_experiment("f2f_init", __doc__.splitlines()[0], config, paper_numbers.TABLE_ROTATION_INIT,
                                        "F2F initialisation", argv, extra_tables=solver_table)

if __name__ == "__main__":
    _common.run_script(main)
