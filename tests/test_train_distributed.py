"""Two processes (jax.distributed over gloo on the CPU) give what one process gives.

The multi-host path of the training loop in miniature: the mesh over both processes'
devices, the global batch assembled from each process's half (``shard_batch``), a
replicated state (``replicate``, a PRNG key included), a jitted data-parallel update,
``host_value`` / ``broadcast_from_primary`` / ``barrier``. The step itself is the
two-device test's business (tests/test_train_loop.py); this one checks the plumbing across
processes, cheaply (one tiny program).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_PROGRAM = textwrap.dedent('''
    import sys
    import numpy as np
    import jax
    import jax.numpy as jnp

    from raumvo_jax.train import distributed
    from raumvo_jax.train.step import make_mesh, replicate, shard_batch

    port, count, index, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    if count > 1:
        distributed.initialize(f"127.0.0.1:{port}", count, index)
    assert jax.process_count() == count and jax.process_index() == index
    mesh = make_mesh()
    assert mesh.devices.size == count, mesh
    rng = np.random.default_rng(0)                        # the same on every process
    inputs = rng.normal(size=(8, 3)).astype(np.float32)   # the global batch
    targets = rng.normal(size=(8,)).astype(np.float32)
    rows = distributed.process_batch_size(8)
    part = slice(index * rows, (index + 1) * rows)        # this process's triplets
    batch = shard_batch({"x": inputs[part], "y": targets[part]}, mesh)
    assert batch["x"].shape == (8, 3)
    state = replicate({"w": np.arange(3, dtype=np.float32), "key": jax.random.key(7)}, mesh)

    @jax.jit
    def update(state, batch):
        def loss(w):
            return jnp.mean((batch["x"] @ w - batch["y"]) ** 2)
        value, grad = jax.value_and_grad(loss)(state["w"])
        key, sub = jax.random.split(state["key"])
        noise = 1e-3 * jax.random.normal(sub, (3,))
        return {"w": state["w"] - 0.1 * grad + noise, "key": key}, value

    state, value = update(state, batch)
    host = distributed.host_value({"w": state["w"], "key": jax.random.key_data(state["key"]), "loss": value})
    from raumvo_jax.train.plateau import PlateauAdam              # the learning-rate plateau on the mesh
    tx = PlateauAdam(learning_rate=1e-3, b1=0.9, b2=0.999, factor=0.5, patience=1)
    opt_state = replicate(tx.init({"w": np.zeros(3, np.float32)}), mesh)
    for mean in (2.0, 2.0):                                          # the second is not lower: halved
        opt_state, halved = tx.end_epoch(opt_state, mean, put=lambda x: replicate(x, mesh))
    rate = distributed.host_value(opt_state.hyperparams["learning_rate"])
    verdict = distributed.broadcast_from_primary(float(index + 1))   # every process gets the primary's
    distributed.barrier("test_done")
    np.savez(out, w=host["w"], key=host["key"], loss=host["loss"], verdict=verdict, rate=rate, halved=halved,
             seed=distributed.process_seed(5), primary=distributed.is_primary())
''')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    port = str(_free_port())
    script = tmp_path / "program.py"
    script.write_text(_PROGRAM)

    def start(count, index):
        return subprocess.Popen([sys.executable, str(script), port, str(count), str(index),
                                 str(tmp_path / f"out_{count}_{index}.npz")], env=env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    children = [start(2, 0), start(2, 1), start(1, 0)]
    for child in children:
        _, stderr = child.communicate(timeout=600)
        assert child.returncode == 0, stderr[-3000:]
    one = np.load(tmp_path / "out_1_0.npz")
    for index in (0, 1):
        two = np.load(tmp_path / f"out_2_{index}.npz")
        # the mean over 8 rows summed in two halves: equal up to float32 rounding
        np.testing.assert_allclose(two["loss"], one["loss"], rtol=1e-6)
        np.testing.assert_allclose(two["w"], one["w"], rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(two["key"], one["key"])     # the replicated key advanced the same
        assert float(two["verdict"]) == 1.0                      # process 0's value on both
        assert bool(two["halved"]) and float(two["rate"]) == float(np.float32(5e-4)) == float(one["rate"])
        assert bool(two["primary"]) == (index == 0)
    seeds = {int(np.load(tmp_path / f"out_2_{i}.npz")["seed"]) for i in (0, 1)}
    assert len(seeds) == 2 and int(one["seed"]) == 5 and 5 in seeds  # own sampler seeds; process 0 keeps the run's
