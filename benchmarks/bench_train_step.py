"""Seconds per training step at 640x192, batch 4, triplets, one scale, both networks, all losses.

Prints a table and one JSON line. Each variant runs in its own process (XLA flags are read at
start-up); variants are interleaved A B A B ... for ``--rounds`` rounds; each pass reports the
median of ``--steps`` timed steps, wall time (``perf_counter``) and this process's CPU time
(``process_time``), and the table gives the median over rounds. On a shared machine CPU time is
the honest figure (wall time also counts the other processes on the same core): say so.

Variants (``--variants``, comma separated), ``BASE[+XLA_FLAGS][@OVERRIDES]``:
  f32          float32 compute, phase 1 (Monodepth2's step: depth on frame t, photometric +
               smoothness; auto-mask on as in Monodepth2 unless ``--no-automask``)
  bf16         model.dtype=bfloat16: bfloat16 convolutions, float32 parameters and losses
  onednn       float32 with model.conv_backend=onednn: forward convolutions and kernel
               gradients by oneDNN (raumvo_jax.nets.onednn; needs the extra raumvo-jax[onednn]);
               its threads follow OMP_NUM_THREADS (set it to 1 beside --threads 1)
  phase2       float32, phase 2: depth on all 3 frames, consistency, rotation loss with F2F
  f32+FLAGS    float32 with XLA_FLAGS=FLAGS, e.g. 'f32+--xla_cpu_use_onednn=true'
  f32@k=v;k=v  float32 with config overrides, e.g. 'f32@model.dtype=bfloat16'
  md2          the PyTorch reference (Monodepth2's own modules through the shared
               ``md2_step.py``), only with ``--md2-step``, ``--md2-src`` and ``--md2-python``

``--threads 1`` (default) runs every child single-threaded: torch.set_num_threads(1), and XLA
with ``--xla_cpu_multi_thread_eigen=false`` (and the CPU affinity: pin with ``taskset -c N``;
XLA's CPU runtime sizes its pool from the affinity mask and runs inline on one CPU, which
``--report-threads`` checks from /proc/self/task). ``--breakdown`` also times the pieces of the
JAX step (depth forward, pose forward, losses forward, value_and_grad, full step) as the
reference README does. Compiled programs are kept in a persistent JAX compilation cache
(``--cache-dir``, default ``$JAX_COMPILATION_CACHE_DIR`` or a folder in the temp dir).

    taskset -c 0 python benchmarks/bench_train_step.py --variants f32,bf16 --rounds 3 --steps 3 \\
        --md2-step MD2_STEP_PY --md2-src MONODEPTH2_CHECKOUT --md2-python TORCH_VENV/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

REPO = pathlib.Path(__file__).resolve().parents[1]

_JAX_CHILD = r'''
import json, os, sys, time
sys.path.insert(0, {repo!r})
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_compilation_cache_dir", {cache!r})
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from raumvo_jax import configs
from raumvo_jax.train.state import create_train_state
from raumvo_jax.train.step import make_train_step, make_loss_fn
sys.path.insert(0, os.path.join({repo!r}, "tests"))
from test_train_step import random_batch

def thread_ticks():
    out = {{}}
    for t in os.listdir("/proc/self/task"):
        s = open(f"/proc/self/task/{{t}}/stat").read().rsplit(")", 1)[1].split()
        out[t] = int(s[11]) + int(s[12])
    return out

def timed(fn, n):
    wall, cpu = [], []
    for _ in range(n):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - w); cpu.append(time.process_time() - c)
    return wall, cpu

config = configs.load("paper", {overrides!r})
phase = {phase}
if phase == 2:
    try:
        import raumvo_jax.f2f  # noqa: F401
    except ImportError:
        config = configs.apply_overrides(config, ["loss.rotation=0.0"])
batch = {{k: jnp.asarray(v) for k, v in random_batch(config, batch_size={batch}).items()}}
state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
step = make_train_step(config.model, config.loss, config.f2f, phase)
w, c = time.perf_counter(), time.process_time()
state, m = step(state, batch); jax.block_until_ready(m)
result = {{"compile_s": time.perf_counter() - w, "compile_cpu_s": time.process_time() - c}}
# The first update from the fixed initial state and batch: equal (to float32 rounding) across
# variants that change only how the same numbers are computed (e.g. xla vs onednn convolutions).
result["first_step"] = {{k: float(v) for k, v in m.items()}}
box = [state]
def one_step():
    box[0], metrics = step(box[0], batch)
    return metrics
ticks0 = thread_ticks()
result["wall"], result["cpu"] = timed(one_step, {steps})
ticks1 = thread_ticks()
result["busy_threads"] = sum(1 for t in ticks1 if ticks1[t] - ticks0.get(t, 0) > 1)
m = one_step()
result["loss"] = float(m["loss"]); result["metrics"] = {{k: float(v) for k, v in m.items()}}
if {breakdown}:
    from raumvo_jax.train.state import make_models
    from raumvo_jax.nets import disparity_to_depth
    depth_net, pose_net = make_models(config.model)
    st = box[0]
    images, aug = batch["images"], batch["images_aug"]
    b = images.shape[0]
    depth_fwd = jax.jit(lambda p, s, x: depth_net.apply({{"params": p, "batch_stats": s}}, x, train=True,
                                                       mutable=["batch_stats"]))
    pa = jnp.concatenate([aug[:, 0], aug[:, 1]]); pb = jnp.concatenate([aug[:, 1], aug[:, 2]])
    pose_fwd = jax.jit(lambda p, s, x, y: pose_net.apply({{"params": p, "batch_stats": s}}, x, y, train=True,
                                                        mutable=["batch_stats"]))
    loss_fn = make_loss_fn(config.model, config.loss, config.f2f, phase)
    loss_fwd = jax.jit(loss_fn)
    grad = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    from raumvo_jax.losses import triplet_losses
    disp = depth_fwd(st.params["depth"], st.batch_stats["depth"], aug[:, 1])[0]
    poses = pose_fwd(st.params["pose"], st.batch_stats["pose"], pa, pb)[0]
    poses = jnp.stack([poses[:b], poses[b:]], axis=1)
    def losses_only(d, pv):
        t = triplet_losses(images, d, disparity_to_depth(d), pv, batch["K"], automask=bool(config["loss"]["automask"]),
                           rng=jax.random.key(1))
        return t["photometric"] + 1e-3 * t["smoothness"]
    warp_loss_fwd = jax.jit(losses_only)
    warp_loss_grad = jax.jit(jax.grad(losses_only, argnums=(0, 1)))
    pieces = {{
        "depth_fwd": lambda: depth_fwd(st.params["depth"], st.batch_stats["depth"], aug[:, 1]),
        "pose_fwd": lambda: pose_fwd(st.params["pose"], st.batch_stats["pose"], pa, pb),
        "warp_loss_fwd": lambda: warp_loss_fwd(disp, poses),
        "warp_loss_fwd_bwd": lambda: warp_loss_grad(disp, poses),
        "loss_fwd": lambda: loss_fwd(st.params, st.batch_stats, batch, jax.random.key(1)),
        "value_and_grad": lambda: grad(st.params, st.batch_stats, batch, jax.random.key(1)),
    }}
    result["breakdown"] = {{}}
    for name, fn in pieces.items():
        w0 = time.perf_counter(); jax.block_until_ready(fn()); cw = time.perf_counter() - w0
        wall, cpu = timed(fn, {steps})
        result["breakdown"][name] = {{"wall": wall, "cpu": cpu, "compile_s": cw}}
print("RESULT " + json.dumps(result))
'''

# The reference: imports the shared md2_step.py (which builds Monodepth2's own networks and
# layers from the checkout in MD2_SRC at import time) and times its ``train_step`` here, so that
# CPU time is measured too and no wait-for-a-quiet-machine loop applies.
_MD2_CHILD = r'''
import json, os, sys, time, importlib.util
sys.argv = ["md2_step.py", "--height", "192", "--width", "640", "--batch", "{batch}", "--scales", "1",
            "--threads", "{threads}"]
spec = importlib.util.spec_from_file_location("md2_step", {md2_step!r})
md2 = importlib.util.module_from_spec(spec); spec.loader.exec_module(md2)
import torch
inputs = md2.make_inputs(md2.opt.batch_size, md2.opt.height, md2.opt.width)
md2.set_mode(True)
md2.train_step(inputs)  # warm-up
wall, cpu = [], []
for _ in range({steps}):
    w, c = time.perf_counter(), time.process_time()
    loss = md2.train_step(inputs)
    wall.append(time.perf_counter() - w); cpu.append(time.process_time() - c)
print("RESULT " + json.dumps({{"wall": wall, "cpu": cpu, "loss": loss, "compile_s": 0.0,
                              "threads": torch.get_num_threads(), "torch": torch.__version__}}))
'''


def _parse_variant(name: str):
    """``BASE[+XLA_FLAGS][@k=v;k=v]`` -> (base, flags, overrides, phase)."""
    spec, _, extra = name.partition("@")
    base, _, flags = spec.partition("+")
    overrides = ["data.image_size=[640, 192]"]
    phase = 1
    if base == "bf16":
        overrides.append("model.dtype=bfloat16")
    elif base == "onednn":
        overrides.append("model.conv_backend=onednn")
    elif base == "phase2":
        phase = 2
    elif base not in ("f32", "onednn", "md2"):
        raise SystemExit(f"unknown variant {name!r}")
    overrides += [kv for kv in extra.split(";") if kv]
    return base, flags, overrides, phase


def run_variant(name: str, args) -> dict:
    base, flags, overrides, phase = _parse_variant(name)
    env = dict(os.environ)
    if base == "md2":
        if not (args.md2_step and args.md2_src and args.md2_python):
            raise SystemExit("variant md2 needs --md2-step, --md2-src and --md2-python")
        env["MD2_SRC"] = args.md2_src
        code = _MD2_CHILD.format(batch=args.batch, threads=args.threads or len(os.sched_getaffinity(0)), steps=args.steps, md2_step=args.md2_step)
        cmd = [args.md2_python, "-c", code]
    else:
        if args.automask:  # Monodepth2's step auto-masks; later overrides may still turn it off
            overrides = overrides[:1] + ["loss.automask=True"] + overrides[1:]
        xla = [env.get("XLA_FLAGS", "")]
        if args.threads == 1:
            xla.append("--xla_cpu_multi_thread_eigen=false")
        xla.append(flags)
        env["XLA_FLAGS"] = " ".join(x for x in xla if x).strip()
        code = _JAX_CHILD.format(repo=os.fspath(REPO), overrides=overrides, phase=phase, batch=args.batch,
                                 steps=args.steps, cache=args.cache_dir, breakdown=bool(args.breakdown))
        cmd = [sys.executable, "-c", code]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if out.returncode or not lines:
        raise SystemExit(f"variant {name} failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="f32,bf16")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1, help="1: single-threaded torch and XLA; 0: defaults")
    parser.add_argument("--no-automask", dest="automask", action="store_false",
                        help="JAX side without Monodepth2's auto-mask (the paper config's default)")
    parser.add_argument("--breakdown", action="store_true", help="also time the pieces of each JAX variant")
    parser.add_argument("--cache-dir", default=os.environ.get("JAX_COMPILATION_CACHE_DIR")
                        or os.path.join(tempfile.gettempdir(), "raumvo_jax_bench_cache"))
    parser.add_argument("--md2-step", help="path of the shared md2_step.py (Monodepth2 timing module)")
    parser.add_argument("--md2-src", help="a checkout of nianticlabs/monodepth2")
    parser.add_argument("--md2-python", help="python of a venv with torch and torchvision")
    parser.add_argument("--json-out", help="append every pass as a JSON line to this file")
    args = parser.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    if args.md2_step and args.md2_src and args.md2_python and "md2" not in variants:
        variants.insert(0, "md2")
    if "md2" in variants and not (args.md2_step and args.md2_src and args.md2_python):
        print("reference md2 skipped (give --md2-step, --md2-src, --md2-python)")
        variants.remove("md2")
    results = {v: {"wall": [], "cpu": [], "compile_s": [], "loss": None} for v in variants}
    for r in range(args.rounds):
        for v in variants:
            out = run_variant(v, args)
            res = results[v]
            res["wall"].append(statistics.median(out["wall"]))
            res["cpu"].append(statistics.median(out["cpu"]))
            res["compile_s"].append(out["compile_s"])
            res["loss"] = out["loss"]
            if "first_step" in out:
                res["first_step"] = out["first_step"]
            if "breakdown" in out:
                res["breakdown"] = {k: {"wall": statistics.median(p["wall"]), "cpu": statistics.median(p["cpu"])}
                                    for k, p in out["breakdown"].items()}
            print(f"round {r} {v}: wall {res['wall'][-1]:.2f} s/step, cpu {res['cpu'][-1]:.2f} s "
                  f"(steps wall {[round(t, 2) for t in out['wall']]} cpu {[round(t, 2) for t in out['cpu']]}, "
                  f"compile {out['compile_s']:.0f} s, loss {out['loss']:.5f}, busy threads "
                  f"{out.get('busy_threads', out.get('threads'))}, load {os.getloadavg()[0]:.1f})", flush=True)
            if "breakdown" in out:
                print("   pieces (median cpu s): " + ", ".join(f"{k} {p['cpu']:.3f}"
                                                          for k, p in res["breakdown"].items()), flush=True)
            if args.json_out:
                with open(args.json_out, "a") as f:
                    f.write(json.dumps({"variant": v, "round": r, **out}) + "\n")
    load = os.getloadavg()
    print(f"\n{'variant':<60} {'cpu s':>7} {'wall s':>7} {'img/s cpu':>9} {'compile s':>9}")
    summary = {}
    for v in dict.fromkeys(variants):  # a variant may be listed twice (e.g. the reference first and last)
        cpu = statistics.median(results[v]["cpu"])
        wall = statistics.median(results[v]["wall"])
        summary[v] = {"cpu_s_per_step": cpu, "wall_s_per_step": wall, "images_per_s_cpu": args.batch / cpu,
                      "images_per_s_wall": args.batch / wall, "rounds_cpu": results[v]["cpu"],
                      "rounds_wall": results[v]["wall"], "compile_s": statistics.median(results[v]["compile_s"]),
                      "loss": results[v]["loss"], "first_step": results[v].get("first_step"),
                      **({"breakdown": results[v]["breakdown"]}
                                                     if "breakdown" in results[v] else {})}
        print(f"{v:<60} {cpu:>7.2f} {wall:>7.2f} {args.batch / cpu:>9.2f} {summary[v]['compile_s']:>9.0f}")
    if "md2" in summary:
        ref = summary["md2"]["cpu_s_per_step"]
        print("speed relative to Monodepth2 (cpu time): " + ", ".join(
            f"{v} {ref / s['cpu_s_per_step']:.2f}x" for v, s in summary.items() if v != "md2"))
    for v, res in summary.items():
        if res.get("first_step"):
            print(f"first update of {v}: loss {res['first_step']['loss']:.10g}, "
                  f"grad_norm {res['first_step']['grad_norm']:.10g}; after the timed steps: loss {res['loss']:.10g}")
    print(f"(threads {args.threads or 'default'}; load average now {load[0]:.1f} on {os.cpu_count()} cores, "
          f"affinity {sorted(os.sched_getaffinity(0))})")
    print(json.dumps({"benchmark": "train_step_640x192_b4", "batch": args.batch, "threads": args.threads,
                      "automask": args.automask, "variants": summary, "loadavg_1min": load[0],
                      "cpu_count": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
