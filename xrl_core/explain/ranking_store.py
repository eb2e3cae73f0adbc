"""Stored rankings, keyed by content: the dashboard's first page reads them instead of scoring."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

from xrl_core import __version__
from xrl_core.data.assets import assets_root
from xrl_core.data.shipped import read_shipped
from xrl_core.explain.metric_choice import MetricChoice, make_scorer, score_choice
from xrl_core.explain.ui_records import ranking_records
from xrl_core.foundations.cache import cache_dir, cache_enabled, cached_json, content_key, read_json_entry
from xrl_core.foundations.io import to_json_bytes
from xrl_core.metrics import DatasetScores
from xrl_core.metrics.baselines import dq_coverage

# Bumped when the rows of a stored ranking change shape or their figures are computed otherwise, so
# rankings stored before are not used (3: importance from V and pi evaluated in float64).
RANKING_FORMAT = 3


def ranking_cache_key(agent_sha256: str, dataset_content_key: str, choice: MetricChoice) -> str:
    """Everything a ranking depends on: the agent file, the episodes, the metric choice, the xrl version."""
    return content_key("ranking", RANKING_FORMAT, __version__, agent_sha256, dataset_content_key, choice.to_dict())


def dataset_content_key(path, env_id: str, file_sha256: str, load: Callable) -> str:
    """The content key of a dataset file (:meth:`Dataset.content_key`), remembered by the file's sha256.

    ``load()`` reads and checks the file whole; its key is stored in the verified disk cache under the
    file's sha256, so a relaunched app finds the stored ranking of a file without decoding its steps
    again. A file whose bytes changed has another sha256; one that fails its checks stores nothing.
    """
    key = content_key("dataset-content-key", __version__, env_id, file_sha256)
    return cached_json("dataset_content_keys", key, lambda: {"content_key": load().content_key()},
                       validate=lambda v: isinstance(v, dict) and isinstance(v.get("content_key"), str)
                       and len(v["content_key"]) == 16
                       and all(c in "0123456789abcdef" for c in v["content_key"]))["content_key"]


def stored_ranking(key: str) -> dict | None:
    """A ranking stored by :func:`cached_ranking`, or shipped with the bundled assets, or None.

    ``assets/rankings/`` holds the rankings of the bundled datasets under the default metric,
    made by ``python assets/build.py --rankings``; they are found by the same content key, so a
    changed agent, dataset, metric or xrl version never uses them.
    """
    if cache_enabled():
        value = read_json_entry(cache_dir() / "rankings" / f"{key}.json", "rankings", key, valid_ranking)
        if value is not None:
            return value
    # Shipped rankings are verified entries too (header, sha256, size, schema); one that fails is
    # ignored and reported (xrl_core.data.shipped), never removed.
    return read_shipped(assets_root() / "rankings" / f"{key}.json", "rankings", key, valid_ranking)


_RANKING_ROW_KEYS = ("episode_id", "rank", "importance", "return", "length", "success", "collected_at_timestep")


def _number(x, none: bool = False) -> bool:
    if x is None:
        return none
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _valid_row(r) -> bool:
    return (isinstance(r, dict) and all(k in r for k in _RANKING_ROW_KEYS)
            and all(isinstance(r[k], int) and not isinstance(r[k], bool) for k in ("episode_id", "rank", "length"))
            and r["length"] >= 0 and _number(r["importance"], none=True) and _number(r["return"])
            and isinstance(r["success"], bool))


def valid_ranking(value) -> bool:
    """The schema of a stored ranking: ``{"rows": [...], "record": {...}}`` with every row's fields, of their
    types (integer ids, ranks and lengths; finite figures; a bool success), ranks 1..n once each and
    episodes once each."""
    if not (isinstance(value, dict) and isinstance(value.get("rows"), list) and isinstance(value.get("record", {}), dict)
            and all(_valid_row(r) for r in value["rows"])):
        return False
    rows = value["rows"]
    return (sorted(r["rank"] for r in rows) == list(range(1, len(rows) + 1))
            and len({r["episode_id"] for r in rows}) == len(rows))


def ranking_payload(dataset, scores: DatasetScores, rows: list[dict] | None = None) -> dict:
    """What :func:`cached_ranking` stores: the ranking rows (``rows`` if already made), how the
    scores were made, and how much of the data the Q-estimator sees (``baselines.dq_coverage``)."""
    return json.loads(to_json_bytes({"rows": ranking_records(dataset, scores) if rows is None else rows,
                                     "record": scores.record, "q_coverage": dq_coverage(*scores.dq_zero_counts())}))


def bundled_ranking(agent, dataset, choice: "MetricChoice | None" = None) -> tuple[str, dict]:
    """(key, payload) of a dataset's ranking under ``choice`` (default metric), to ship with the assets."""
    choice = choice or MetricChoice.make()
    scores = score_choice(make_scorer(agent, dataset, choice), choice)
    payload = ranking_payload(dataset, scores)
    # A path on the machine that built it means nothing elsewhere: the record's, and the Q-estimator's
    # (a tabular Q records the file it was fitted on).
    payload["record"]["dataset_path"] = None
    fitted_on = (payload["record"].get("q_estimator") or {}).get("fitted_on")
    if isinstance(fitted_on, dict) and "dataset_path" in fitted_on:
        fitted_on["dataset_path"] = None
    return ranking_cache_key(agent.sha256, dataset.content_key(), choice), payload


def cached_ranking(key: str, compute: Callable[[], dict]) -> dict:
    """``compute()`` (:func:`ranking_payload`) once per key, on disk.

    Lets a UI show a ranking it computed before without loading the agent again.
    """
    return cached_json("rankings", key, lambda: json.loads(to_json_bytes(compute())), validate=valid_ranking)
