"""Trains for real on one CPU core on the synthetic world (``raumvo synth``) in about an hour.

192x64 images, batch 4, epochs of 1000 triplets (250 steps), phase 1 for epochs 0-9, phase 2
for epochs 10-11; per-epoch odometry on three of the training sequences (00-02, whole: t_err
needs 100 m segments). Learning rate 1e-4 with Monodepth2's auto-mask; the last pose layer
starts at zero, the translation is scaled by 0.1 and the rotation by 1.0 (radians), and the
depth range is [0.01, 10] (the same 1000x span as Monodepth2's [0.1, 100]), so that depth and
translation learn at one pace from scratch. Why each value: docs/notes/issue-14-config.md
(and the measurements in docs/notes/issue-7.md, "Learning check").
"""

from ml_collections import ConfigDict

from raumvo_jax.configs import paper


def get_config() -> ConfigDict:
    config = paper.get_config()
    config.name = "cpu_small"
    config.data.update(image_size=[192, 64], train_sequences=None, test_sequences=None, max_matches=256)
    config.train.update(batch_size=4, samples_per_epoch=1000, max_epochs=12, phase2_mode="epoch", phase2_epoch=10,
                        log_every=5)
    config.optim.update(learning_rate=1e-4, plateau_patience=4)
    config.loss.update(automask=True)
    config.model.update(pose_zero_init=True, pose_translation_scale=0.1, pose_rotation_scale=1.0,
                        min_depth=0.01, max_depth=10.0)
    config.eval.update(sequences=["00", "01", "02"], stride=1, max_frames=None, batch_size=16)
    return config
