"""Tables (Table 1 layout) and PNG plots."""

import csv
import io

import numpy as np
import pytest
from eval_synthetic import drive, perturb

from raumvo_jax.eval import (
    evaluate,
    evaluate_sequence_detailed,
    format_table,
    plot_rotation_errors,
    plot_segment_errors,
    plot_trajectories,
    write_tables,
)


@pytest.fixture(scope="module")
def metrics():
    gts = {s: drive(160, seed=i) for i, s in enumerate(["03", "09"])}
    return evaluate(gts, {s: perturb(g, 3) for s, g in gts.items()}, "7dof")


def test_markdown_rows_and_columns(metrics):
    lines = format_table(metrics, "markdown").splitlines()
    assert lines[0] == "| metric (7dof) | 03 | 09 | Train Avg. | Tot. Avg. |"
    assert [line.split("|")[1].strip() for line in lines[2:]] == [
        "t_err (%)", "r_err (deg/100m)", "ATE (m)", "RPE (m)", "RPE (deg)"]
    ate = [float(c) for c in lines[4].strip("|").split("|")[1:]]
    s = metrics["sequences"]
    assert ate == [round(s["03"]["ate"], 3), round(s["09"]["ate"], 3),
                   round(metrics["train_avg"]["ate"], 3), round(metrics["total_avg"]["ate"], 3)]


def test_csv_parses_back(metrics):
    rows = list(csv.reader(io.StringIO(format_table(metrics, "csv"))))
    assert rows[0] == ["metric", "03", "09", "Train Avg.", "Tot. Avg."]
    assert float(rows[1][2]) == pytest.approx(metrics["sequences"]["09"]["t_err"], abs=1e-6)


def test_latex_rows(metrics, tmp_path):
    tex = format_table(metrics, "latex")
    body = [line for line in tex.splitlines() if line.endswith(r"\\")]
    assert len(body) == 6 and all(line.count("&") == 1 + 4 for line in body)
    assert "Train Avg. Err. & Tot. Avg. Err." in body[0]
    paths = write_tables(metrics, tmp_path)
    assert sorted(p.rsplit(".", 1)[1] for p in paths) == ["csv", "md", "tex"]
    none_metrics = dict(metrics, sequences={k: dict(v, t_err=None) for k, v in metrics["sequences"].items()})
    assert "| t_err (%) | - | - |" in format_table(none_metrics, "markdown")
    with pytest.raises(ValueError, match="unknown format 'html'"):
        format_table(metrics, "html")


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plots_write_pngs(tmp_path):
    gt = drive(260, seed=4)
    ev = evaluate_sequence_detailed(gt, perturb(gt, 5))
    w, h = _png_size(tmp_path.joinpath(plot_trajectories(ev.T_w_gt, {"noisy": ev.T_w_pred}, tmp_path / "t.png", title="x").split("/")[-1]))
    assert 300 < w < 1500 and 300 < h < 1500
    w2, h2 = _png_size(tmp_path.joinpath(plot_segment_errors({"noisy": ev.metrics["per_length"]}, tmp_path / "s.png").split("/")[-1]))
    assert w2 > h2
    _png_size(tmp_path.joinpath(plot_rotation_errors({"noisy": ev}, tmp_path / "r.png").split("/")[-1]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.png", "s.png", "t.png"]
    assert np.isfinite(ev.rpe_rot).all()


def test_comparison_rows_print_our_values_and_mark_published_ones():
    from raumvo_jax.eval import comparison_csv, comparison_markdown, rows_from_evaluation

    evaluation = {"sequences": {"09": {"t_err": 1.23456, "ate": None}}, "total_avg": {"t_err": 2.0, "ate": 3.5}}
    rows = rows_from_evaluation("ours", evaluation, ["09", "total_avg"], metrics=("t_err", "ate"))
    assert rows == [{"method": "ours", "metric": "t_err", "source": "ours", "09": 1.23456, "total_avg": 2.0},
                    {"method": "ours", "metric": "ate", "source": "ours", "09": None, "total_avg": 3.5}]
    paper = [{"method": "X", "metric": "t_err", "source": "paper", "09": float("nan"), "total_avg": 4.0}]
    text = comparison_markdown(["09", "total_avg"], rows + paper).splitlines()
    assert text[0] == "| method | metric | 09 | total avg |"
    assert text[2:] == ["| ours | t_err (%) | 1.235 | 2.000 |", "|  | ATE (m) | - | 3.500 |",
                        "| X (paper) | t_err (%) | - | 4.000 |"]
    back = list(csv.reader(io.StringIO(comparison_csv(["09", "total_avg"], rows))))
    assert back == [["method", "source", "metric", "09", "total_avg"], ["ours", "ours", "t_err", "1.23456", "2"],
                    ["ours", "ours", "ate", "", "3.5"]]


def _savefig_pixels(fig, tmp_path):
    from PIL import Image

    fig.savefig(tmp_path / "ref.png", dpi=110, bbox_inches="tight")
    return np.asarray(Image.open(tmp_path / "ref.png"))


@pytest.mark.parametrize("title_y", [None, 1.6])
def test_one_draw_crop_is_savefig_tight(tmp_path, title_y):
    """The PNG from one draw, cropped to the tight box + 0.1 in, has savefig(bbox_inches="tight")'s
    size and picture (edges may move by under a pixel: antialiasing differs on ~6 % of pixels, by
    more than half the range on under 1 %); a
    title placed past the canvas (Agg would clip it) falls back to savefig itself, same bytes."""
    from PIL import Image

    from raumvo_jax.eval import plots

    def figure():
        fig = plots._figure((6.5, 6.5))  # the trajectory plot's size: its labels lie inside the canvas
        ax = fig.subplots()
        ax.plot(np.arange(50.0), np.sin(np.arange(50.0) / 5), label="sine")
        plots._label(ax, "frame", "value (deg)")
        ax.set_title("a title", y=title_y)
        return fig

    ours = np.asarray(Image.open(plots._save(figure(), tmp_path / "ours.png")))
    ref = _savefig_pixels(figure(), tmp_path)
    assert ours.shape == ref.shape
    gap = np.abs(ours.astype(int) - ref.astype(int)).max(axis=-1)
    differ = (gap > 0).mean()
    if title_y is None:
        assert plots._tight_pixels(figure()) is not None
        assert differ < 0.10 and (gap > 128).mean() < 0.01
        ink = lambda im: (im[..., :3].min(axis=-1) < 128).mean()  # noqa: E731
        assert ink(ours) == pytest.approx(ink(ref), rel=0.05)
    else:
        assert plots._tight_pixels(figure()) is None and differ == 0
