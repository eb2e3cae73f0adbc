"""Stored per-step inputs of a few episodes, keyed by content: a page that shows one episode draws it without the agent.

What a radical term reads for an episode (:class:`xrl_core.metrics.importance.StepInputs`) is the episode's own
actions and rewards (in the dataset) plus what the agent and the Q-estimator say about it: Q, V and pi of
its steps, and three dataset-wide figures (gamma, the V range over the whole dataset for ``v_norm``, and
the median |V(o_T)| of its successful episodes for ``v_goal:final=median_success``). Those are stored here
for the top-ranked episodes of a dataset, so the One trajectory page shows the paper's pick on a fresh
server without torch, the agent or a pass over every observation (issue 26); every other episode is
scored as before. The arrays are float64 bytes (base64), so the figures a page shows from them are the
Scorer's bit for bit (tests/test_episode_store.py).

The bundled datasets ship theirs in ``assets/episode_inputs/`` (``python assets/build.py --rankings``);
a shipped file is a verified entry (:mod:`xrl_core.data.shipped`): a torn, edited or foreign one is ignored.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping

import numpy as np

from xrl_core import __version__
from xrl_core.data.assets import assets_root
from xrl_core.data.shipped import read_shipped
from xrl_core.foundations.cache import cache_dir, cache_enabled, cached_json, content_key, read_json_entry
from xrl_core.metrics import DEFAULT_TOP_K, Scorer
from xrl_core.metrics.importance import StepInputs, TrajectoryScore, assemble_inputs, trajectory_score

NAMESPACE = "episode_inputs"
# Bumped when what is stored, or how its figures are computed, changes: entries stored before are never read.
EPISODE_INPUTS_FORMAT = 1
_ARRAYS = ("q_t", "v_t", "probs_t")


def episode_inputs_key(agent_sha256: str, dataset_content_key: str, q_estimator: str, q_params: Mapping) -> str:
    """Everything the stored inputs depend on: the agent file, the episodes, the Q-estimator and its
    parameters, the xrl version (not the metric: every metric scores from the same inputs)."""
    return content_key("episode-inputs", EPISODE_INPUTS_FORMAT, __version__, agent_sha256, dataset_content_key,
                       q_estimator, dict(q_params))


def _encode(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"shape": list(a.shape), "f8": base64.b64encode(a.tobytes()).decode("ascii")}


def _decode(d) -> np.ndarray | None:
    """The float64 array of an encoded one, or None if it is not one (shape and byte count must agree)."""
    if not (isinstance(d, dict) and isinstance(d.get("shape"), list) and isinstance(d.get("f8"), str)
            and 1 <= len(d["shape"]) <= 2
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in d["shape"])):
        return None
    try:
        raw = base64.b64decode(d["f8"], validate=True)
    except ValueError:
        return None
    if len(raw) != 8 * math.prod(d["shape"]):
        return None
    return np.frombuffer(raw, dtype="<f8").reshape(d["shape"]).astype(np.float64)


def episode_inputs_payload(scorer: Scorer, episode_ids) -> dict:
    """What is stored: the dataset-wide figures and, per episode id, its Q, V and pi rows (from ``scorer``)."""
    episodes = {}
    for ep in episode_ids:
        inputs = scorer.inputs(int(ep))
        episodes[str(int(ep))] = {name: _encode(getattr(inputs, name)) for name in _ARRAYS}
    return {"gamma": float(scorer.gamma), "v_range": [float(x) for x in scorer.v_range],
            "v_final_success_median": float(scorer.v_final["success_median"]), "episodes": episodes}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def valid_episode_inputs(value) -> bool:
    """The schema of stored inputs: finite dataset-wide figures, and per episode Q (T, K), V (T+1,) and
    pi (T, K) of float64, finite, pi a distribution per step."""
    if not (isinstance(value, dict) and _finite(value.get("gamma")) and isinstance(value.get("v_range"), list)
            and len(value["v_range"]) == 2 and all(_finite(x) for x in value["v_range"])
            and _finite(value.get("v_final_success_median")) and isinstance(value.get("episodes"), dict)):
        return False
    for ep, arrays in value["episodes"].items():
        if not (isinstance(ep, str) and ep.lstrip("-").isdigit() and isinstance(arrays, dict)):
            return False
        q, v, p = (_decode(arrays.get(name)) for name in _ARRAYS)
        if q is None or v is None or p is None or q.ndim != 2 or p.shape != q.shape or v.shape != (q.shape[0] + 1,):
            return False
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v)) and np.all(np.isfinite(p))):
            return False
        if len(p) and not (np.all(p >= -1e-6) and np.allclose(p.sum(axis=1), 1.0, atol=1e-4)):
            return False
    return True


def stored_episode_inputs(key: str) -> dict | None:
    """Inputs stored by :func:`cached_episode_inputs`, or shipped with the bundled assets, or None."""
    if cache_enabled():
        value = read_json_entry(cache_dir() / NAMESPACE / f"{key}.json", NAMESPACE, key, valid_episode_inputs)
        if value is not None:
            return value
    return read_shipped(assets_root() / NAMESPACE / f"{key}.json", NAMESPACE, key, valid_episode_inputs)


def cached_episode_inputs(key: str, scorer: Scorer, episode_ids) -> dict:
    """:func:`episode_inputs_payload` once per key, on disk."""
    return cached_json(NAMESPACE, key, lambda: episode_inputs_payload(scorer, episode_ids),
                       validate=valid_episode_inputs)


def stored_step_inputs(payload: dict, spec, traj) -> StepInputs | None:
    """The :class:`StepInputs` of ``traj`` from stored inputs, the same as the Scorer's; None where the
    payload does not hold this episode or its arrays do not fit it (its length, the env's actions)."""
    arrays = payload["episodes"].get(str(int(traj.episode_id)))
    if arrays is None:
        return None
    q, v, p = (_decode(arrays[name]) for name in _ARRAYS)
    if q.shape != (traj.length, spec.n_actions) or p.shape != q.shape or v.shape != (traj.length + 1,):
        return None
    return assemble_inputs(spec, traj, q, v, p, float(payload["gamma"]),
                           (float(payload["v_range"][0]), float(payload["v_range"][1])),
                           float(payload["v_final_success_median"]))


def bundled_episode_inputs(scorer: Scorer, ranking_rows: list[dict], agent_sha256: str, choice,
                           top: int = DEFAULT_TOP_K) -> tuple[str, dict]:
    """(key, payload) of a dataset's top ``top`` ranked episodes (``ranking_rows``, rank order), to ship."""
    ids = [r["episode_id"] for r in sorted(ranking_rows, key=lambda r: r["rank"])[:top]]
    key = episode_inputs_key(agent_sha256, scorer.dataset.content_key(), choice.q_estimator, choice.q_params_dict)
    return key, episode_inputs_payload(scorer, ids)


def score_step_inputs(inputs: StepInputs, choice, traj, spec) -> TrajectoryScore:
    """The episode's scores under ``choice`` (a MetricChoice) from its inputs: the Scorer's own function."""
    return trajectory_score(spec, traj, inputs, choice.metric, None, choice.aggregate)
