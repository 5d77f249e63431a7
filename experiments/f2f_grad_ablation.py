"""F2F supervision through ``stop``, ``implicit`` and ``unrolled`` adjoints: the jax.grad ablation.

Phase 2 of RAUM-VO supervises the pose network's rotation with F2F's (the rotation loss).
``stop`` treats F2F's rotation as a fixed target (the paper); ``implicit`` differentiates the
solution by the implicit function theorem; ``unrolled`` backpropagates through the
Levenberg-Marquardt iterations, so gradients also reach the start (the network's own
rotation). Same seed, same phase-1 warm start, same batches for the three; recorded:

- training curves (total loss, rotation loss, F2F success) per step;
- the norm of the rotation loss's gradient that reaches the pose network's parameters;
- seconds per step;
- final r_err / t_err (and the other KITTI metrics) of RAUM-VO odometry on the test sequence.

    python experiments/f2f_grad_ablation.py                # synthetic world
    python experiments/f2f_grad_ablation.py --kitti ROOT   # KITTI (trains, so: long)
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np

import _common

CONFIG = {
    "world": "cpu_small",
    "kitti_sequences": ["09"],
    "adjoints": ["stop", "implicit", "unrolled"],
    "warmup_steps": 40,       # phase 1, shared by the three runs
    "steps": 40,              # phase 2 steps per adjoint
    "log_every": 4,           # steps between gradient-norm measurements
    "seed": 0,
    "needs_checkpoint": False,  # it trains its own three models
}


def _train_config(setup, world: dict, config: dict):
    from raumvo_jax import configs

    train_config = configs.load(world["train_config"])
    train_config.data.image_size = list(_common.image_size(setup))
    train_config.seed = int(config["seed"])
    return configs.validate(train_config)


def _pose_grad_norm_fn(train_config):
    """jit(params, batch_stats, batch, rng) -> |d rotation loss / d pose params| (the ablation's quantity)."""
    import jax
    import optax

    from raumvo_jax.train.step import make_loss_fn

    loss_fn = make_loss_fn(train_config.model, train_config.loss, train_config.f2f, phase=2)

    def rotation_term(params, batch_stats, batch, rng):
        _, (terms, _) = loss_fn(params, batch_stats, batch, rng)
        return terms["rotation"]

    def norm(params, batch_stats, batch, rng):
        grads = jax.grad(rotation_term)(params, batch_stats, batch, rng)
        return optax.global_norm(grads["pose"]), optax.global_norm(grads["depth"])

    return jax.jit(norm)


def main(argv=None, config=CONFIG) -> dict:
    import jax

    from raumvo_jax.train import model_from_state
    from raumvo_jax.train.state import create_train_state
    from raumvo_jax.train.step import make_mesh, make_train_step, replicate, shard_batch

    started = time.time()
    args = _common.parse_args("f2f_grad_ablation", __doc__.splitlines()[0], config, argv)
    setup = _common.prepare(args, config, kitti_sequences=config["kitti_sequences"], need_checkpoint=False)
    world = _common.WORLDS[args.world]
    train_config = _train_config(setup, world, config)
    batches = _common.training_batches(setup, train_config, config["warmup_steps"] + config["steps"], config["seed"])

    # Placed on the device mesh as raumvo_jax.train's loop does, so the loop's compiled steps
    # (same config, same shapes) are the ones used here.
    mesh = make_mesh()
    batches = [shard_batch(b, mesh) for b in batches]
    state = replicate(create_train_state(jax.random.key(config["seed"]), train_config.model, train_config.optim,
                                         train_config.data.image_size), mesh)
    step1 = make_train_step(train_config.model, train_config.loss, train_config.f2f, phase=1)
    for batch in batches[: config["warmup_steps"]]:
        state, _ = step1(state, batch)
    warm = jax.device_get(state)  # the shared start of the three runs

    curves, final = {}, {}
    for adjoint in config["adjoints"]:
        cfg = copy.deepcopy(train_config)
        cfg.f2f.adjoint = adjoint
        step2 = make_train_step(cfg.model, cfg.loss, cfg.f2f, phase=2)
        grad_norm = _pose_grad_norm_fn(cfg)
        state = replicate(warm, mesh)
        record = {"step": [], "loss": [], "rotation": [], "photometric": [], "f2f_success": [], "seconds": [],
                  "grad_step": [], "rotation_grad_pose": [], "rotation_grad_depth": []}
        if setup.progress:
            print(f"  adjoint {adjoint}: {config['steps']} phase-2 steps", flush=True)
        for k, batch in enumerate(batches[config["warmup_steps"]:]):
            if k % config["log_every"] == 0:
                g_pose, g_depth = grad_norm(state.params, state.batch_stats, batch, jax.random.key(k))
                record["grad_step"].append(k)
                record["rotation_grad_pose"].append(float(g_pose))
                record["rotation_grad_depth"].append(float(g_depth))
            t0 = time.perf_counter()
            state, metrics = step2(state, batch)
            metrics = jax.device_get(metrics)
            record["seconds"].append(time.perf_counter() - t0)
            record["step"].append(k)
            for key in ("loss", "rotation", "photometric", "f2f_success"):
                record[key].append(float(metrics.get(key, np.nan)))
        curves[adjoint] = record
        host = jax.device_get(state)
        model = model_from_state(cfg, host.params, host.batch_stats, which=f"ablation_{adjoint}")
        label = f"RAUM-VO ({adjoint})"
        reports = _common.run_modes(setup, {label: {"mode": "raumvo", "max_matches": cfg.data.max_matches}},
                                    model=model)
        final[adjoint] = _common.score_runs(reports)[label]

    columns = list(config["adjoints"])
    rows = []
    for metric in ("t_err", "r_err", "ate", "rpe_trans", "rpe_rot"):
        row = {"method": "RAUM-VO odometry", "metric": metric, "source": "ours"}
        for adjoint in columns:
            row[adjoint] = final[adjoint]["total_avg"][metric]
        rows.append(row)
    for metric, key, reduce in (("rotation_grad_pose (mean)", "rotation_grad_pose", np.mean),
                                ("rotation loss (last 5 steps)", "rotation", lambda v: np.mean(v[-5:])),
                                ("F2F success (mean)", "f2f_success", np.mean),
                                ("seconds per step (median)", "seconds", lambda v: np.median(v[1:]))):
        row = {"method": "training", "metric": metric, "source": "ours"}
        for adjoint in columns:
            row[adjoint] = float(reduce(np.asarray(curves[adjoint][key], np.float64)))
        rows.append(row)
    paths = _common.write_table(setup.out, "f2f_grad_ablation", "F2F rotation loss through three adjoints",
                                columns, rows,
                                notes=[f"Same seed ({config['seed']}), same {config['warmup_steps']} phase-1 steps, "
                                       f"same {config['steps']} phase-2 batches for each adjoint."])
    paths.append(_plot_curves(setup, curves))
    paths.append(_common.write_json(setup.out, "f2f_grad_ablation", {"curves": curves, "final": final,
                                                                    "config": config}))
    _common.report("f2f_grad_ablation", paths, started)
    return {"curves": curves, "final": final, "paths": paths}


def _plot_curves(setup, curves) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for adjoint, rec in curves.items():
        axes[0].plot(rec["step"], rec["loss"], label=adjoint)
        axes[1].plot(rec["step"], rec["rotation"], label=adjoint)
        axes[2].plot(rec["grad_step"], rec["rotation_grad_pose"], marker="o", label=adjoint)
    axes[0].set_title("total loss"); axes[1].set_title("rotation loss (L1, rad)")
    axes[2].set_title("|d rotation loss / d pose params|"); axes[2].set_yscale("symlog", linthresh=1e-8)
    for ax in axes:
        ax.set_xlabel("phase-2 step"); ax.legend()
    fig.tight_layout()
    path = setup.out / "f2f_grad_ablation_curves.png"
    setup.out.mkdir(parents=True, exist_ok=True)
    tmp = setup.out / ".f2f_grad_ablation_curves.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)


if __name__ == "__main__":
    _common.run_script(main)
