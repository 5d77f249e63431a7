"""``raumvo demo`` from a cold start, timed stage by stage: the stage table (wall and CPU seconds).

Runs the demo in a child process with everything a first run finds empty: a fresh ``HOME``,
``XDG_CACHE_HOME`` (the oneDNN build's cache), ``MPLCONFIGDIR``, ``RAUMVO_JAX_CACHE_DIR`` and
``--out`` (so the demo's JAX compilation cache under ``--out/.jax_cache`` is empty too), all
in a temporary folder (``--keep`` leaves it). The child wraps the demo's stage functions and
the training loop's pieces (no code of the project changes) and books each call's wall
seconds (``perf_counter``), CPU seconds (user + sys of the process and of its finished
children, e.g. the C++ compiler of the oneDNN build) and the JAX compile seconds spent inside
it (tracing, lowering and XLA's compile, wall seconds, from ``jax.monitoring``):

    render, match            the demo's stages 1-2 (the synthetic world, SIFT matches)
    setup                    train() before the first step: configs, data, the model's init
    phase 1, phase 2         the epochs' steps (their first step's compilation included)
    epoch eval               the per-epoch odometry and depth on the training sequences
    checkpoints              the checkpoints written after each epoch
    odometry                 stage 4: both checkpoints on the test sequence
    scoring + plots          stage 5: tables, the trajectory plot and the depth strip
    start-up                 the interpreter and the imports before the demo starts

The machine is shared: CPU seconds are the figure to compare; the load average before and
after is printed beside the table. Prints the table (markdown) and one JSON line.

    python benchmarks/bench_demo.py                 # the demo as `raumvo demo` runs it
    python benchmarks/bench_demo.py -- --train-minutes 1     # extra arguments for `raumvo demo`
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]

_CHILD = r'''
import faulthandler, json, os, resource, sys, time
faulthandler.enable()  # a crash in a custom call: the Python stack of every thread on stderr
t0_wall = time.perf_counter()
if {source!r}:
    sys.path.insert(0, {source!r})  # another checkout's raumvo_jax (before the editable install's finder)

def cpu():
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime

import jax
from jax import monitoring
from raumvo_jax import demo, cli
from raumvo_jax.train import loop

rows, stack, compiles = {{}}, [], {{"n": 0}}

def on_duration(event, duration, **kwargs):
    if event in ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                 "/jax/core/compile/backend_compile_duration"):
        if stack:
            rows[stack[-1]]["compile_s"] += duration
        if event.endswith("backend_compile_duration"):
            compiles["n"] += 1
            if stack:
                rows[stack[-1]]["programs"] += 1

monitoring.register_event_duration_secs_listener(on_duration)

def booked(name, fn):
    def wrapper(*args, **kwargs):
        key = name(args, kwargs) if callable(name) else name
        row = rows.setdefault(key, {{"wall_s": 0.0, "cpu_s": 0.0, "compile_s": 0.0, "programs": 0, "calls": 0}})
        outer = stack[-1] if stack else None
        stack.append(key)
        w, c = time.perf_counter(), cpu()
        try:
            return fn(*args, **kwargs)
        finally:
            dw, dc = time.perf_counter() - w, cpu() - c
            stack.pop()
            row["wall_s"] += dw; row["cpu_s"] += dc; row["calls"] += 1
            print(f"[bench_demo] {{key}}: {{dw:.1f}} s wall, {{dc:.1f}} s CPU (load {{os.getloadavg()[0]:.1f}})",
                  file=sys.stderr, flush=True)
            if outer is not None:  # the outer row keeps only its own time
                rows[outer]["wall_s"] -= dw; rows[outer]["cpu_s"] -= dc
    return wrapper

demo._render = booked("render", demo._render)
demo._match = booked("match", demo._match)
demo._odometry = booked("odometry", demo._odometry)
demo._score = booked("scoring + plots", demo._score)
loop.train = booked("setup", loop.train)   # what train() does outside the wrapped pieces below
loop.train_epoch = booked(lambda a, k: "phase %d" % a[4]["phase"], loop.train_epoch)
loop.evaluate_epoch = booked("epoch eval", loop.evaluate_epoch)
loop.save_checkpoint = booked("checkpoints", loop.save_checkpoint)
startup = {{"wall_s": time.perf_counter() - t0_wall, "cpu_s": cpu()}}
w, c = time.perf_counter(), cpu()
code = cli.main(["demo", *sys.argv[2:]])
total = {{"wall_s": time.perf_counter() - w, "cpu_s": cpu() - c}}
with open(sys.argv[1], "w") as f:
    json.dump({{"rows": rows, "startup": startup, "demo": total, "programs": compiles["n"], "code": code}}, f)
'''

ORDER = ("render", "match", "setup", "phase 1", "phase 2", "epoch eval", "checkpoints", "odometry",
         "scoring + plots")


def run_cold(demo_args: list[str], keep: bool, source: str | None = None) -> dict:
    """One cold ``raumvo demo`` in a child with fresh caches; returns its measurements."""
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="bench_demo_"))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "RAUMVO_"))}
    env.update(HOME=str(scratch / "home"), XDG_CACHE_HOME=str(scratch / "cache"), MPLCONFIGDIR=str(scratch / "mpl"),
               RAUMVO_JAX_CACHE_DIR=str(scratch / "raumvo-cache"), PYTHONUNBUFFERED="1")
    (scratch / "home").mkdir()
    result_path = scratch / "result.json"
    load_before = os.getloadavg()
    started = time.perf_counter()
    cmd = [sys.executable, "-c", _CHILD.format(source=source or ""), str(result_path), "--out", str(scratch / "out"),
           "--no-progress", *demo_args]
    subprocess.run(cmd, env=env, check=True, cwd=scratch)
    wall = time.perf_counter() - started
    result = json.loads(result_path.read_text())
    if result["code"]:
        raise SystemExit(f"raumvo demo failed (exit code {result['code']}); its output is above")
    result.update(process_wall_s=wall, load_before=load_before, load_after=os.getloadavg(),
                  metrics=json.loads((scratch / "out" / "metrics.json").read_text()))
    if not keep:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    else:
        result["scratch"] = str(scratch)
    return result


def table(result: dict) -> str:
    rows = result["rows"]
    lines = ["| stage | wall s | CPU s | of which JAX compile, wall s (programs) |", "|---|---:|---:|---:|"]
    for key in ("start-up",) + ORDER:
        row = result["startup"] if key == "start-up" else rows.get(key)
        if row is None:
            continue
        comp = f"{row['compile_s']:.1f} ({row['programs']})" if "compile_s" in row else "-"
        lines.append(f"| {key} | {row['wall_s']:.1f} | {row['cpu_s']:.1f} | {comp} |")
    total_compile = sum(r["compile_s"] for r in rows.values())
    lines.append(f"| **whole process** | **{result['process_wall_s']:.1f}** | "
                 f"**{result['startup']['cpu_s'] + result['demo']['cpu_s']:.1f}** | "
                 f"{total_compile:.1f} ({result['programs']}) |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder (printed)")
    parser.add_argument("--source", help="a checkout whose raumvo_jax to run instead of the installed one "
                        "(the before of a before / after comparison)")
    parser.add_argument("demo_args", nargs="*", help="after '--': arguments for raumvo demo")
    args = parser.parse_args(argv)
    result = run_cold(args.demo_args, args.keep, args.source)
    print(table(result))
    print(f"load average (1, 5, 15 min) before {result['load_before']}, after {result['load_after']}; "
          f"{os.cpu_count()} CPUs")
    metrics = result["metrics"]
    print("test sequence", metrics["sequence"], {k: {m: v.get(m) for m in ("t_err", "r_err", "ate")}
                                                 for k, v in metrics["metrics"].items()})
    print(json.dumps({k: v for k, v in result.items() if k != "metrics"} | {"test_metrics": metrics["metrics"],
                                                                             "depth": metrics["depth"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
