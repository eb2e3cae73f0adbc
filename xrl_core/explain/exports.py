"""What the front-ends write out: CSV of records and the ranking export (``xrl rank --json``, downloads)."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence

from xrl_core.explain.report import ranking_summary, v_final_columns
from xrl_core.metrics import DEFAULT_TOP_K, DatasetScores, Scorer


# -- exports -----------------------------------------------------------------------------------
def records_csv(records: Sequence[Mapping], columns: Sequence[str] | None = None) -> bytes:
    """CSV bytes of a list of flat dicts (column order from ``columns`` or the first record)."""
    buf = io.StringIO()
    cols = list(columns) if columns else (list(records[0]) if records else [])
    # CRLF, as RFC 4180 has it: Python's writer quotes a cell holding any character of the line terminator,
    # so with "\n" alone a cell holding "\r" went out unquoted and split its row in two.
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\r\n")
    writer.writeheader()
    for r in records:
        writer.writerow({k: _csv_value(r.get(k)) for k in cols})
    return buf.getvalue().encode()


# A cell a spreadsheet reads as a formula when it starts with one of these (formula injection: a dataset's
# policy "=HYPERLINK(...)" would run in the Rankings CSV). Such string cells get a leading quote, which
# spreadsheets show as text; numbers are never strings here, so -1.5 stays a number.
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def csv_text(text: str) -> str:
    """``text`` as a CSV cell no spreadsheet evaluates: a leading ``'`` where it starts like a formula."""
    return "'" + text if text.startswith(FORMULA_STARTS) else text


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return v
    if isinstance(v, float):
        return repr(float(v)) if math.isfinite(v) else str(float(v))  # numpy 2 reprs np.float64 as np.float64(x)
    if isinstance(v, (list, tuple, dict)):
        return csv_text(json.dumps(v))
    if isinstance(v, str):
        return csv_text(v)
    return v


def ranking_export(scorer: Scorer, scores: DatasetScores, pick_from: int = DEFAULT_TOP_K, top: int = 0,
                   filters: Mapping | None = None, episodes_before_filter: int | None = None,
                   aggregate: str = "mean", intervals=None, seed: int = 0) -> dict:
    """The ranking as ``xrl rank --json`` prints it and the dashboard's download holds it: one
    function, so the same selection gives the same bytes (:func:`to_json_bytes`) from both
    (``seed``: chance's Monte-Carlo draws, 0 in both by default)."""
    dataset = scorer.dataset
    ranked = scores.ranking()
    shown = ranked if top == 0 else ranked[:top]
    pick = scores.select(pick_from)
    v_final = v_final_columns(scores)
    return {
        "env_id": dataset.env_id,
        "dataset": str(dataset.path) if dataset.path else None,
        "episodes": len(dataset),
        "filter": dict(filters) if filters else None,
        "episodes_before_filter": len(dataset) if episodes_before_filter is None else int(episodes_before_filter),
        "trajectories": [{"episode_id": r.episode_id, "importance": r.importance, "return": r.episode_return,
                          "length": r.length, "success": r.success, "rank": r.rank,
                          "collected_at_timestep": r.collected_at_timestep,
                          "v_final_abs": v_final[r.episode_id][0],
                          "v_final_percentile": v_final[r.episode_id][1]} for r in shown],
        "selected": {**pick.to_dict(), "rule": f"best return, then shortest, among the top {pick_from}"},
        "metric": scores.metric.to_dict(),
        "aggregate": aggregate,
        "q_estimator": scorer.estimator.record(),
        **ranking_summary(scorer, scores, pick_from, intervals, seed=seed),
    }
