"""Trains for real on one core of this CPU on the synthetic world (``raumvo synth``) in about an hour.

192x64 images, batch 4, epochs of 1000 triplets (250 steps, ~1 s per phase-1 step on one
core), phase 1 for epochs 0-9 (2500 steps), phase 2 for epochs 10-11 (500 steps);
per-epoch odometry on three of the training sequences (00-02, whole: t_err needs 100 m
segments). Measured in docs/notes/issue-7.md ("Learning check").
"""

import paper  # sibling file; raumvo_jax.train.config.load_config puts this folder on sys.path


def get_config() -> dict:
    config = paper.get_config()
    config["name"] = "cpu_small"
    config["data"].update(image_size=[192, 64], train_sequences=None, test_sequences=None, max_matches=256)
    config["train"].update(batch_size=4, samples_per_epoch=1000, max_epochs=12, phase2_mode="epoch", phase2_epoch=10,
                           log_every=5)
    # lr 2e-4 without auto-masking drove every depth to max_depth within 30 steps (disparity
    # saturated at 0, identity warps); with the paper's 1e-4 and Monodepth2's auto-mask the mean
    # depth grew far slower. lr 2e-4 with the pose settings below drove the depth to min_depth
    # instead (200-step probe). See docs/notes/issue-7.md.
    config["optim"].update(learning_rate=1e-4, plateau_patience=4)
    config["loss"].update(automask=True)
    # From scratch (no ImageNet weights here) Monodepth2's random initial motions (0.01 x a
    # random decoder output) made the depth run away towards max_depth (mean 0.2 m -> 6.8 m in
    # 75 steps) while the translation kept a random direction: the static-scene minimum. The
    # last pose layer now starts at zero (identity motions: no depth gradient until the pose
    # network has moved) and the translation is scaled by 0.1 instead of 0.01, so that it learns
    # at the depth's pace (probe: depth median stayed 0.14-0.20, the predicted translation and
    # the depth agreed on one scale, ground truth / network ~ 100 for both). Started at zero,
    # a rotation scaled by 0.01 stayed at 0.01 deg per frame for 200 steps (truth: 0.8 deg
    # mean); scaled by 0.1 it learnt the direction of the yaw in 500 steps (correlation 0.26
    # with the ground truth) but 38 times too small: the rotation is scaled by 1.0 (radians).
    config["model"].update(pose_zero_init=True, pose_translation_scale=0.1, pose_rotation_scale=1.0)
    # That scale (~1/100 of metres) put the near road (2-5 m) below Monodepth2's 0.1 minimum;
    # the range [0.01, 10] (the same 1000x span) holds the synthetic world's 1-250 m at it.
    config["model"].update(min_depth=0.01, max_depth=10.0)
    config["eval"].update(sequences=["00", "01", "02"], stride=1, max_frames=None, batch_size=16)
    return config
