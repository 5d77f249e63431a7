"""The paper's table "PnP vs Pose Network": pose network, PnP, F2F + PnP, F2F + pose network.

All four use the Simple-Mono-VO (phase-1) networks, as the paper's table does: PnP with
RANSAC on the matches back-projected through the depth network, F2F's rotation with PnP's
translation, and F2F's rotation with the pose network's translation (RAUM-VO without the
rotation loss).

    python experiments/pnp_vs_posenet.py
    python experiments/pnp_vs_posenet.py --kitti ROOT --checkpoint runs/paper
"""

from __future__ import annotations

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
    return _common.run_table_experiment("pnp_vs_posenet", __doc__.splitlines()[0], config, paper_numbers.TABLE_PNP,
                                        "PnP vs pose network", argv)

if __name__ == "__main__":
    _common.run_script(main)
