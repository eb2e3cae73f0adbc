"""Formula injection in the CSV downloads (issue 30): a string cell that starts like a spreadsheet formula
(``= + - @``, tab, carriage return) is written with a leading quote, in every column of every CSV the
project offers (Rankings, Counterfactual results); numbers, negative ones included, stay numbers."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from xrl_core.explain import exports, ui_records

LEADS = ["=", "+", "-", "@", "\t", "\r"]
PAYLOADS = ['HYPERLINK("http://evil.example","x")', "1+1", "cmd|' /C calc'!A0", "SUM(A1:A9)", ""]
SAFE = ["stochastic", "deterministic", "a=b", " =x", "'=already", "1.5", "[1]", "(=)"]
CSV_COLUMNS = {"ranking": ui_records.RANKING_COLUMNS, "branches": ui_records.BRANCH_COLUMNS}


def _cells(data: bytes) -> list[dict]:
    return list(csv.DictReader(io.StringIO(data.decode(), newline="")))


@pytest.mark.parametrize("table", sorted(CSV_COLUMNS))
@pytest.mark.parametrize("lead", LEADS, ids=repr)
def test_every_string_cell_that_starts_like_a_formula_is_quoted(table, lead):
    columns = CSV_COLUMNS[table]
    for column in columns:
        for payload in PAYLOADS:
            value = lead + payload
            row = {c: 1 for c in columns} | {column: value}
            (out,) = _cells(exports.records_csv([row], columns))
            assert out[column] == "'" + value, (column, value, out[column])


@pytest.mark.parametrize("inside", ["\r", "\n", "\r\n", ",", '"'])
def test_a_cell_holding_a_line_break_or_a_quote_stays_one_cell(inside):
    """Row injection: a policy holding a line break must not start a forged row."""
    value = f"stochastic{inside}=HYPERLINK(1),evil"
    rows = _cells(exports.records_csv([{"policy": value, "return": -1.0}], ["policy", "return"]))
    assert rows == [{"policy": value, "return": "-1.0"}]


@pytest.mark.parametrize("value", SAFE)
def test_text_that_does_not_start_like_a_formula_is_left_as_it_is(value):
    (out,) = _cells(exports.records_csv([{"policy": value}], ["policy"]))
    assert out["policy"] == value


@pytest.mark.parametrize("value", [-1, -1.5, -0.0, -1e300, float("-inf"), np.float64(-2.5), np.int64(-3), -(2**62),
                                   True, False, None])
def test_numbers_stay_numbers(value):
    (out,) = _cells(exports.records_csv([{"return": value}], ["return"]))
    if value is None:
        assert out["return"] == ""
    elif isinstance(value, bool):
        assert out["return"] == str(value)
    else:
        assert not out["return"].startswith("'") and float(out["return"]) == float(value)


@pytest.mark.parametrize("lead", LEADS, ids=repr)
def test_a_datasets_policy_reaches_the_rankings_csv_quoted(tmp_path, lead):
    """End to end: a dataset file whose policy cells start like formulas, loaded, ranked, exported."""
    from xrl_core.explain import metric_choice
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import Dataset, load_dataset, save_dataset

    base = load_dataset(bundled("Acrobot-v1").dataset("frozen"))
    from dataclasses import replace

    trajs = [replace(t, policy=lead + PAYLOADS[i % len(PAYLOADS)]) for i, t in enumerate(base.trajectories[:5])]
    path = save_dataset(Dataset("Acrobot-v1", trajs), tmp_path / "evil.parquet")
    dataset = load_dataset(path)
    choice = metric_choice.MetricChoice.make(q_estimator="tabular")
    scorer = metric_choice.make_scorer(load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1"), dataset, choice)
    rows = ui_records.ranking_records(dataset, metric_choice.score_choice(scorer, choice))
    cells = _cells(exports.records_csv(rows, ui_records.RANKING_COLUMNS))
    assert len(cells) == 5
    for row, cell in zip(rows, cells):
        assert cell["policy"] == "'" + row["policy"]
        assert float(cell["return"]) == pytest.approx(row["return"])  # negative returns stay numbers
        assert not cell["return"].startswith("'")
