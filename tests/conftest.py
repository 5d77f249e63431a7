"""Test configuration in the spirit of optimistix's: strict JAX semantics.

- float64 is available everywhere: reference checks run in float64 and code
  under test must keep the dtype it is given (float32 arrays stay float32).
- implicit rank promotion raises, so ``(3,) + (B, 3)`` is a bug, not a broadcast.
"""

import os
import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("RAUMVO_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session", autouse=True)
def _session_compilation_cache(tmp_path_factory):
    """One persistent XLA compilation cache per pytest session (it starts empty).

    Many tests build the same small programs (smoke networks, F2F solves); XLA on a 2-core CPU
    would compile each of them again. Results are unchanged; only compile time is saved.
    """
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    from _jax_cache import cache_dir, compilation_cache

    with compilation_cache(cache_dir(tmp_path_factory)):
        yield


@pytest.fixture
def shared_data() -> pathlib.Path:
    """``../shared/data`` (real KITTI poses, frames, published trajectories), or skip."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real reference data not found at {SHARED_DATA} (a user's clone has no ../shared; "
                    "set RAUMVO_SHARED_DATA to its data folder to run these tests)")
    return SHARED_DATA
