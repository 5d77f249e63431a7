"""Writing results atomically, for scripts and notebooks outside the package.

The public names of the package's own writers (:mod:`raumvo_jax._atomic`): a reader sees the
old file or the complete new one, and errors name the final path.

- ``atomic_write_text(path, text)``; ``atomic_write_json(path, payload, **json_dump_kwargs)``
  (``allow_nan=False``: a NaN is refused, naming its key);
- ``atomic_path(path, suffix=...)``: a temporary name for writers that need a file name
  (``savefig``, ``np.savez``), renamed into place when the block ends.
"""

from raumvo_jax._atomic import atomic_path, atomic_write_json, atomic_write_text

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_path"]
