"""The paper's table "Scale alignment": F2F and essential-matrix translations scaled by the depth network.

Rotation from F2F in all rows; the translation is F2F's (or the five-point essential
matrix's) unit direction times the scale that aligns its triangulated points with the
depth network's (the paper's procedure), falling back to the pose network's translation
where the alignment fails; the last row keeps the pose network's translation (RAUM-VO).
A second table gives how often each scaled translation was accepted (paper: 93-97 %).

    python experiments/scale_alignment.py
    python experiments/scale_alignment.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

import numpy as np

import _common
import paper_numbers

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": ["09", "10"],
    "metrics": ["t_err", "ate", "rpe_trans"],
    "runs": {
        "F2F translation": {"which": "raumvo", "mode": "scale_aligned", "scale_source": "f2f"},
        "Essential-matrix translation": {"which": "raumvo", "mode": "scale_aligned", "scale_source": "essential"},
        "Pose network (RAUM-VO)": {"which": "raumvo", "mode": "raumvo"},
    },
    "paper_rows": {"f2f": "F2F translation", "essential": "Essential-matrix translation",
                   "pose_net": "Pose network (RAUM-VO)"},
}


def acceptance_table(setup, results) -> list[str]:
    """How often each scaled translation was accepted (the rest fell back to the pose network)."""
    accepted = []
    for label, per_seq in results.items():
        if any(res.settings.mode != "scale_aligned" for res in per_seq.values()):
            continue
        row = {"method": label, "metric": "accepted_pct", "source": "ours"}
        for name, res in per_seq.items():
            row[name] = 100.0 * float(np.mean(res.diagnostics.translation_source != "pose_net"))
        accepted.append(row)
    return _common.write_table(setup.out, "scale_alignment_accepted",
                               "Scaled translations accepted (%; the rest fell back to the pose network)",
                               list(setup.sequences), accepted)


def main(argv=None, config=CONFIG) -> dict:
    return _common.run_table_experiment("scale_alignment", __doc__.splitlines()[0], config,
                                        paper_numbers.TABLE_SCALE_ALIGNMENT, "Scale alignment", argv,
                                        extra_tables=acceptance_table)

if __name__ == "__main__":
    _common.run_script(main)
