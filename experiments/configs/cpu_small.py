"""Trains for real on this 2-core CPU in about an hour on the synthetic world (``raumvo synth``).

Small images (192x64), batch 4, short epochs; phase 2 starts at a fixed epoch.
"""

import paper  # sibling file; raumvo_jax.train.config.load_config puts this folder on sys.path


def get_config() -> dict:
    config = paper.get_config()
    config["name"] = "cpu_small"
    config["data"].update(image_size=[192, 64], train_sequences=None, test_sequences=None, max_matches=256)
    config["train"].update(batch_size=4, samples_per_epoch=200, max_epochs=9, phase2_mode="epoch", phase2_epoch=6,
                           log_every=10)
    config["optim"].update(learning_rate=2e-4, plateau_patience=4)
    config["eval"].update(stride=1, max_frames=None, batch_size=16)  # whole sequences: t_err needs 100 m segments
    return config
