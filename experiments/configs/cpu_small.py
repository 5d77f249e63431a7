"""Trains for real on this 2-core CPU on the synthetic world (``raumvo synth``): about an hour when idle.

Small images (192x64), batch 4, short epochs (100 triplets); phase 2 starts at epoch 5.
"""

import paper  # sibling file; raumvo_jax.train.config.load_config puts this folder on sys.path


def get_config() -> dict:
    config = paper.get_config()
    config["name"] = "cpu_small"
    config["data"].update(image_size=[192, 64], train_sequences=None, test_sequences=None, max_matches=256)
    config["train"].update(batch_size=4, samples_per_epoch=100, max_epochs=8, phase2_mode="epoch", phase2_epoch=5,
                           log_every=2)
    # lr 2e-4 without auto-masking drove every depth to max_depth within 30 steps (disparity
    # saturated at 0, identity warps); with the paper's 1e-4 and Monodepth2's auto-mask the mean
    # depth grew far slower (0.2 m -> 1.6 m in the first 24 steps). See docs/notes/issue-7.md.
    config["optim"].update(learning_rate=1e-4, plateau_patience=4)
    config["loss"].update(automask=True)
    config["eval"].update(stride=1, max_frames=None, batch_size=16)  # whole sequences: t_err needs 100 m segments
    return config
