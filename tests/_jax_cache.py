"""A persistent JAX compilation cache for the end-to-end tests (odometry, experiments, notebooks).

Those tests build small networks again and again (a train state, a ``Model`` per checkpoint
load, the notebooks' kernels): identical programs that XLA would compile each time, the
dominant cost on a 2-core CPU. With the cache the first compile of a program is kept on disk
(one folder per pytest session) and every later one - a new closure in this process or a
notebook kernel - is a lookup. Results do not change; only compile time does.
"""

from __future__ import annotations

import contextlib
import os
import pathlib

ENV = "JAX_COMPILATION_CACHE_DIR"


def cache_dir(tmp_path_factory) -> pathlib.Path:
    """The session's cache folder (the same for every module of one pytest run)."""
    path = tmp_path_factory.getbasetemp() / "raumvo_jax_compilation_cache"
    path.mkdir(exist_ok=True)
    return path


@contextlib.contextmanager
def compilation_cache(path: pathlib.Path):
    """Use ``path`` as JAX's persistent cache inside the block (and for subprocesses through
    ``JAX_COMPILATION_CACHE_DIR``); restore the previous setting after it."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    old_dir = jax.config.jax_compilation_cache_dir
    old_min = jax.config.jax_persistent_cache_min_compile_time_secs
    old_env = os.environ.get(ENV)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    os.environ[ENV] = str(path)
    cc.reset_cache()
    try:
        yield path
    finally:
        jax.config.update("jax_compilation_cache_dir", old_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)
        if old_env is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = old_env
        cc.reset_cache()
