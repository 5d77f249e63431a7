"""Result tables shaped like the paper's Table 1 (markdown, CSV, LaTeX).

Public API (stable)
-------------------
- :func:`format_table` ``(metrics, fmt="markdown", *, method=None) -> str``
- :func:`write_tables` ``(metrics, out_dir, *, stem="metrics") -> list[paths]``

``metrics`` is the dict of :func:`raumvo_jax.eval.kitti_metrics.evaluate`
(the ``metrics.json`` shape). Rows: t_err (%), r_err (deg/100 m), ATE (m),
RPE (m), RPE (deg); columns: the sequences, then "Train Avg." (when 00-08
sequences were evaluated) and "Tot. Avg.". Digits as the paper: three
decimals everywhere (the paper prints its own rows with three). Undefined
values (no 100 m segment) print as "-".
"""

from __future__ import annotations

import csv
import io
import os

from raumvo_jax.eval.trajectory_io import _write_atomic

__all__ = ["ROWS", "format_table", "write_tables"]

#: (metric key, markdown/CSV label, LaTeX label)
ROWS = (
    ("t_err", "t_err (%)", r"$t_{err}$ (\%)"),
    ("r_err", "r_err (deg/100m)", r"$r_{err}$ ($^\circ$/100m)"),
    ("ate", "ATE (m)", r"ATE (m)"),
    ("rpe_trans", "RPE (m)", r"RPE (m)"),
    ("rpe_rot", "RPE (deg)", r"RPE ($^\circ$)"),
)
FORMATS = ("markdown", "csv", "latex")


def _columns(metrics: dict) -> list[tuple[str, dict]]:
    cols = list(metrics["sequences"].items())
    if metrics.get("train_avg") is not None:
        cols.append(("Train Avg.", metrics["train_avg"]))
    if metrics.get("total_avg") is not None:
        cols.append(("Tot. Avg.", metrics["total_avg"]))
    return cols


def _cell(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(metrics: dict, fmt: str = "markdown", *, method: str | None = None) -> str:
    """The table as text. fmt: "markdown", "csv" or "latex" (tabular rows, no preamble).

    method: a name for the first column of LaTeX rows (the paper's "Method").
    """
    if fmt not in FORMATS:
        raise ValueError(f"format_table: unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    cols = _columns(metrics)
    names = [name for name, _ in cols]
    if fmt == "markdown":
        head = f"| metric ({metrics.get('align', '?')}) | " + " | ".join(names) + " |"
        rule = "| --- |" + " ---: |" * len(names)
        body = [f"| {label} | " + " | ".join(_cell(c[key]) for _, c in cols) + " |" for key, label, _ in ROWS]
        return "\n".join([head, rule, *body]) + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["metric", *names])
        for key, label, _ in ROWS:
            writer.writerow([label, *(_cell(c[key], 6) for _, c in cols)])
        return buf.getvalue()
    spec = "c | c | " + " ".join("c" for _ in metrics["sequences"]) + "".join(
        " | c" for n in names if n in ("Train Avg.", "Tot. Avg.")
    )
    lines = [
        f"% KITTI odometry, alignment {metrics.get('align', '?')}; \\begin{{tabular}}{{{spec}}}",
        "Method & Metric & " + " & ".join(n.replace("Avg.", "Avg. Err.") for n in names) + r" \\",
    ]
    for i, (key, _, latex) in enumerate(ROWS):
        first = (method or "") if i == 0 else ""
        lines.append(f"{first} & {latex} & " + " & ".join(_cell(c[key]) for _, c in cols) + r" \\")
    return "\n".join(lines) + "\n"


def write_tables(metrics: dict, out_dir, *, stem: str = "metrics") -> list[str]:
    """Write ``stem.md``, ``stem.csv``, ``stem.tex`` into ``out_dir`` atomically; returns the paths."""
    paths = []
    for fmt, ext in (("markdown", "md"), ("csv", "csv"), ("latex", "tex")):
        path = os.path.join(os.fspath(out_dir), f"{stem}.{ext}")
        _write_atomic(path, format_table(metrics, fmt))
        paths.append(path)
    return paths
