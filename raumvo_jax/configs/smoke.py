"""Seconds-long runs for tests: 64x32 images, batch 2, a few steps per epoch, tiny networks."""

from ml_collections import ConfigDict

from raumvo_jax.configs import paper


def get_config() -> ConfigDict:
    config = paper.get_config()
    config.name = "smoke"
    config.data.update(image_size=[64, 32], train_sequences=None, test_sequences=None, max_matches=32)
    config.train.update(batch_size=2, samples_per_epoch=4, max_epochs=2, phase2_mode="epoch", phase2_epoch=1,
                        log_every=1)
    config.optim.update(plateau_patience=1)
    config.f2f.update(max_steps=5, min_matches=4)
    config.model.update(encoder_blocks=[1, 1, 1, 1], width_divisor=8)
    config.eval.update(max_frames=6, batch_size=4)
    return config
