"""The paper's Table 1 ("Odometry quantitative evaluation"): our Simple-Mono-VO and RAUM-VO.

Simple-Mono-VO is the phase-1 network's own poses (mode ``pose_net``); RAUM-VO is the
phase-2 network with F2F's rotation (mode ``raumvo``, F2F started from the network's
rotation). A second table gives the depth errors of both checkpoints where the sequences have
ground-truth depth (the synthetic world's; KITTI's odometry sequences have none here). On KITTI (``--kitti ROOT --checkpoint CKPT``) the peers' published numbers are
printed beside ours; on the synthetic world (the default) they are printed as a separate
block, for the table's shape only.

    python experiments/main_table.py                      # synthetic world, small model
    python experiments/main_table.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import _common
import paper_numbers

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": paper_numbers.SEQUENCES,     # Table 1: 00-10
    "runs": {
        "Simple-Mono-VO": {"which": "simple_mono_vo", "mode": "pose_net"},
        "RAUM-VO": {"which": "raumvo", "mode": "raumvo", "f2f_init": "pose_net"},
    },
    "depth": True,   # the depth errors of both checkpoints, as a second table (no ground truth on KITTI)
    "paper_rows": {"ORB-SLAM2 (w/o LC)": "ORB-SLAM2 (w/o LC)", "VISO2": "VISO2", "SfM-Learner": "SfM-Learner",
              "SC-SfMLearner": "SC-SfMLearner", "Simple-Mono-VO": "Simple-Mono-VO", "DF-VO (Mono)": "DF-VO (Mono)",
              "RAUM-VO": "RAUM-VO"},
}


def main(argv=None, config=CONFIG) -> dict:
    return _common.run_table_experiment("main_table", __doc__.splitlines()[0], config, paper_numbers.TABLE_MAIN,
                                        "Odometry, {where} (7-DoF alignment)", argv)

if __name__ == "__main__":
    _common.run_script(main)
