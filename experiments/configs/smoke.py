"""The packaged ``smoke`` config (raumvo_jax/configs/smoke.py), kept here for the commands the notes name
(``raumvo train --config experiments/configs/smoke.py``); ``--config smoke`` is the same."""

from raumvo_jax.configs.smoke import get_config  # noqa: F401
