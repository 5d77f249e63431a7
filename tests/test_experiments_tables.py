"""The experiments' tables: the paper's transcribed numbers and the table writers."""

from __future__ import annotations

import csv
import pathlib
import sys

import numpy as np
import pytest

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import paper_numbers  # noqa: E402


@pytest.mark.parametrize("name", ["TABLE_MAIN", "TABLE_ROTATION_INIT", "TABLE_PNP"])
def test_published_averages_agree_with_the_transcribed_sequences(name):
    # The paper prints each row's "Train Avg." (00-08) and "Tot. Avg." (00-10): an
    # independent check that every value was transcribed into the right place.
    table = getattr(paper_numbers, name)
    for method, metrics in table.items():
        for metric, values in metrics.items():
            assert len(values) == len(paper_numbers.MAIN_COLUMNS), (method, metric)
            v = np.asarray(values)
            np.testing.assert_allclose(v[:9].mean(), v[11], atol=6e-3 * max(1.0, abs(v[11])), err_msg=f"{method} {metric}")
            np.testing.assert_allclose(v[:11].mean(), v[12], atol=6e-3 * max(1.0, abs(v[12])), err_msg=f"{method} {metric}")


def test_rows_shared_between_tables_are_the_same_numbers():
    # RAUM-VO appears in Table 1 and in the initialisation table; Simple-Mono-VO in
    # Table 1, the PnP table and the gt test (09, 10).
    assert paper_numbers.TABLE_MAIN["RAUM-VO"] == paper_numbers.TABLE_ROTATION_INIT["pose_net"]
    assert paper_numbers.TABLE_MAIN["Simple-Mono-VO"] == paper_numbers.TABLE_PNP["pose_net"]
    for metric, values in paper_numbers.TABLE_GT_TEST["Simple-Mono-VO"].items():
        assert values == paper_numbers.TABLE_MAIN["Simple-Mono-VO"][metric][9:11]
    for metric in ("t_err", "ate", "rpe_trans"):
        assert paper_numbers.TABLE_SCALE_ALIGNMENT["pose_net"][metric] == paper_numbers.TABLE_MAIN["RAUM-VO"][metric][9:11]


def _evaluation(values):
    seqs = {name: {m: v for m in paper_numbers.METRICS} for name, v in values.items()}
    mean = {m: float(np.mean(list(values.values()))) for m in paper_numbers.METRICS}
    return {"align": "7dof", "sequences": seqs, "train_avg": None, "total_avg": mean}


def test_tables_hold_our_rows_and_a_separate_block_of_published_numbers(tmp_path):
    import _common

    setup = _common.Setup(root="", sequences=["00", "01"], ground_truth={}, checkpoint="", matches="",
                          synthetic=True, out=tmp_path, work=tmp_path)
    evaluation = _evaluation({"00": 1.5, "01": 2.5})
    columns = _common.columns_for(setup, evaluation)
    assert columns == ["00", "01", "total_avg"]  # no train average in this evaluation
    with_train = dict(evaluation, train_avg=evaluation["total_avg"])
    assert _common.columns_for(setup, with_train) == ["00", "01", "total_avg"]  # synthetic: 00-08 are not KITTI's split
    assert _common.columns_for(["00", "01"], with_train) == ["00", "01", "train_avg", "total_avg"]
    rows = _common.rows_from_evaluation("ours-A", evaluation, columns)
    assert [r["metric"] for r in rows] == list(paper_numbers.METRICS)
    assert rows[0]["00"] == 1.5 and rows[0]["total_avg"] == 2.0
    inline, block = _common.paper_rows_for(setup, paper_numbers.TABLE_GT_TEST, {"Simple-Mono-VO": "SMVO"})
    assert inline == [] and block[0] == ["09", "10"]
    md, cs = _common.write_table(tmp_path, "t", "Title", columns, rows, block=block)
    text = pathlib.Path(md).read_text()
    assert "| ours-A | t_err (%) | 1.500 | 2.500 | 2.000 |" in text
    assert "| SMVO (paper) | t_err (%) | 13.625 | 11.131 |" in text
    with open(cs) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 5 + 5
    paper_t = [r for r in table if r["source"] == "paper" and r["metric"] == "t_err"][0]
    assert float(paper_t["09"]) == 13.625 and paper_t["00"] == ""
    # On KITTI the published numbers share our columns.
    setup.synthetic = False
    setup.sequences = ["09", "10"]
    inline, block = _common.paper_rows_for(setup, paper_numbers.TABLE_MAIN, {"RAUM-VO": "RAUM-VO"})
    assert block is None and inline[0]["09"] == 2.927
    assert inline[0]["total_avg"] is None  # the paper's is over 00-10, ours over 09-10
    setup.sequences = list(paper_numbers.SEQUENCES)
    inline, _ = _common.paper_rows_for(setup, paper_numbers.TABLE_MAIN, {"RAUM-VO": "RAUM-VO"})
    assert inline[0]["train_avg"] == 3.517 and inline[0]["total_avg"] == 3.675
