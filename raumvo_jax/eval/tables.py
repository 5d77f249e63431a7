"""Result tables shaped like the paper's Table 1 (markdown, CSV, LaTeX).

Public API (stable)
-------------------
- :func:`format_table` ``(metrics, fmt="markdown", *, method=None) -> str``
- :func:`write_tables` ``(metrics, out_dir, *, stem="metrics") -> list[paths]``
- Comparison tables (methods as rows, the experiment scripts' shape): :func:`rows_from_evaluation`
  ``(method, evaluation, columns) -> rows``, :func:`comparison_markdown` and :func:`comparison_csv`
  ``(columns, rows) -> str``; a row is ``{"method", "metric", "source", <column>: value}`` with
  ``source`` ``ours`` or ``paper`` (published numbers). ``METRICS`` / ``METRIC_LABELS``: the keys
  and printed names of the rows.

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
import math
import os

from raumvo_jax.eval.trajectory_io import _write_atomic

__all__ = ["ROWS", "METRICS", "METRIC_LABELS", "format_table", "write_tables", "rows_from_evaluation",
           "comparison_markdown", "comparison_csv"]

#: (metric key, markdown/CSV label, LaTeX label)
ROWS = (
    ("t_err", "t_err (%)", r"$t_{err}$ (\%)"),
    ("r_err", "r_err (deg/100m)", r"$r_{err}$ ($^\circ$/100m)"),
    ("ate", "ATE (m)", r"ATE (m)"),
    ("rpe_trans", "RPE (m)", r"RPE (m)"),
    ("rpe_rot", "RPE (deg)", r"RPE ($^\circ$)"),
)
FORMATS = ("markdown", "csv", "latex")
METRICS = tuple(key for key, _, _ in ROWS)
METRIC_LABELS = {key: label for key, label, _ in ROWS}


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


def rows_from_evaluation(method: str, evaluation: dict, columns, metrics=METRICS, source: str = "ours") -> list[dict]:
    """Comparison-table rows of one method from an ``evaluate`` dict, one row per metric.

    columns: sequence names, ``train_avg`` and ``total_avg`` (a column the evaluation lacks is None).
    """
    rows = []
    for metric in metrics:
        row = {"method": method, "metric": metric, "source": source}
        for col in columns:
            block = evaluation.get(col) if col in ("train_avg", "total_avg") else evaluation["sequences"].get(col)
            row[col] = None if block is None else block.get(metric)
        rows.append(row)
    return rows


def _comparison_cell(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return _cell(value)


def comparison_markdown(columns, rows) -> str:
    """Markdown of comparison rows: method (printed once per block, ``(paper)`` for published
    rows), metric label, then the columns with three decimals ("-" where undefined)."""
    header = ["method", "metric"] + [c.replace("_", " ") for c in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] * len(header)) + "|"]
    previous = None
    for row in rows:
        method = row["method"] + (" (paper)" if row["source"] == "paper" else "")
        shown = method if method != previous else ""
        previous = method
        lines.append("| " + " | ".join([shown, METRIC_LABELS.get(row["metric"], row["metric"])]
                                       + [_comparison_cell(row.get(c)) for c in columns]) + " |")
    return "\n".join(lines) + "\n"


def comparison_csv(columns, rows) -> str:
    """CSV of comparison rows: method, source, metric key, then the columns (6 significant digits,
    empty where undefined)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["method", "source", "metric"] + list(columns))
    for row in rows:
        writer.writerow([row["method"], row["source"], row["metric"]]
                        + ["" if row.get(c) is None else f"{row[c]:.6g}" for c in columns])
    return buffer.getvalue()
