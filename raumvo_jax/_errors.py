"""The error type of bad user input, shared by every command (``raumvo_jax.cli`` prints it as
one line and exits with status 2); at the bottom of the layers so any command module may raise it."""


class UserError(Exception):
    """An error caused by the user's input: printed as one line, exit code 2."""
