"""The packaged ``cpu_small`` config (raumvo_jax/configs/cpu_small.py), kept here for the commands the notes name
(``raumvo train --config experiments/configs/cpu_small.py``); ``--config cpu_small`` is the same."""

from raumvo_jax.configs.cpu_small import get_config  # noqa: F401
