"""The packaged ``paper`` config (raumvo_jax/configs/paper.py), kept here for the commands the notes name
(``raumvo train --config experiments/configs/paper.py``); ``--config paper`` is the same."""

from raumvo_jax.configs.paper import get_config  # noqa: F401
