"""The explanation flow as plain functions: what the dashboard (and scripts) call.

Everything here is pure Python over the core objects, with no UI code: scoring a dataset under one
metric, the ranking table, the paper's pick, critical states, the metric comparison, counterfactual
tables, plain-language sentences for the guided demo, and exports (CSV, JSON). The dashboard only
lays these out.

Scoring is done through :class:`Scorer`: an agent, a dataset, one radical term and one Q-estimator,
fitted once. It gives per-step ``dQ``, ``R`` and ``I`` for every trajectory of the dataset and can
score a new trajectory (a counterfactual branch) the same way.
"""

# COORDINATION NOTE (from the lead, 13:40): xrl_core.metrics has landed (commit 13adb74) with
# Scorer, DatasetScores, MetricSpec, report_metrics, select_best, RankedTrajectory, ParamSpec
# declarations (RADICALS[name].params), and a report module is coming for the paper tables and
# Spearman. Please build on those and delete the duplicates here (MetricChoice/Scorer/
# DatasetScores/spearman/paper_pick/PAPER_TOP5 etc.): one implementation of each thing. Keep in this
# module only what the dashboard needs on top (tables, sentences, exports). Remove this note then.

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.envs import EnvSpec, get_env_spec
from xrl_core.errors import DatasetError, InvalidParameterError
from xrl_core.trajectory import FROZEN_POLICY, Trajectory

ProgressFn = Callable[[int, int], None]

AGGREGATES = ("mean", "sum", "max")
DEFAULT_METRIC = "v_goal"
DEFAULT_Q_ESTIMATOR = "tabular"
DEFAULT_TOP_K = 5
# Lookahead Q branches every action at every step; above this many steps a whole-dataset ranking
# takes minutes, so the UI asks for the tabular estimator instead.
LOOKAHEAD_STEP_LIMIT = 3000

# The paper's Tables 1 and 2 (top-5 mean length and mean return per radical term). The paper ran
# LunarLander-v2; v3 is the same task in Gymnasium 1.x.
PAPER_TOP5 = {
    "Acrobot-v1": {
        "classic": (70.0, -69.0), "naive": (70.0, -69.0), "entropy": (73.2, -72.2),
        "bellman": (70.8, -69.8), "v_norm": (70.0, -69.0), "v_goal": (68.8, -67.8),
    },
    "LunarLander-v3": {
        "classic": (1000.0, 116.87), "bellman": (1000.0, 117.37), "naive": (433.2, 188.12),
        "entropy": (871.0, 121.27), "v_norm": (1000.0, 120.59), "v_goal": (319.2, 207.13),
    },
}


# -- the metric a user chose -------------------------------------------------------------------
@dataclass(frozen=True)
class MetricChoice:
    """A radical term and a Q-estimator with their parameters, and how steps add up to I_tau."""

    metric: str = DEFAULT_METRIC
    metric_params: tuple = ()  # sorted (name, value) pairs, hashable for caches
    q_estimator: str = DEFAULT_Q_ESTIMATOR
    q_params: tuple = ()
    aggregate: str = "mean"

    @classmethod
    def make(cls, metric: str = DEFAULT_METRIC, metric_params: Mapping | None = None,
             q_estimator: str = DEFAULT_Q_ESTIMATOR, q_params: Mapping | None = None,
             aggregate: str = "mean") -> "MetricChoice":
        """A validated choice: unknown names and out-of-range parameters raise here."""
        from xrl_core.metrics.q_estimators import Q_ESTIMATORS
        from xrl_core.metrics.params import resolve_params
        from xrl_core.metrics.radical import get_radical

        term = get_radical(metric)
        mp = term.resolve(metric_params)
        est_cls = Q_ESTIMATORS[q_estimator]
        qp = resolve_params(est_cls.PARAMS, q_params, f"Q-estimator {q_estimator!r}")
        if aggregate not in AGGREGATES:
            raise InvalidParameterError(f"aggregate must be one of {', '.join(AGGREGATES)}; got {aggregate!r}")
        return cls(metric, _frozen(mp), q_estimator, _frozen(qp), aggregate)

    @property
    def metric_params_dict(self) -> dict:
        return {k: _thaw(v) for k, v in self.metric_params}

    @property
    def q_params_dict(self) -> dict:
        return {k: _thaw(v) for k, v in self.q_params}

    @property
    def label(self) -> str:
        """e.g. ``v_goal`` or ``kl:gaussian`` (the primary parameter, as the CLI writes it)."""
        from xrl_core.metrics.radical import get_radical

        primary = get_radical(self.metric).primary
        if primary:
            return f"{self.metric}:{self.metric_params_dict[primary]}"
        return self.metric

    def to_dict(self) -> dict:
        return {"metric": self.metric, "metric_params": self.metric_params_dict, "q_estimator": self.q_estimator,
                "q_params": self.q_params_dict, "aggregate": self.aggregate}


def _frozen(d: Mapping) -> tuple:
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items()))


def _thaw(v):
    return list(v) if isinstance(v, tuple) else v


def metric_declarations() -> list[dict]:
    """Every radical term with its title, formula and parameter declarations (for drawing widgets)."""
    from xrl_core.metrics.radical import RADICALS

    return [term.to_dict() for _, term in RADICALS.items()]


def q_estimator_declarations() -> list[dict]:
    from xrl_core.metrics.q_estimators import Q_ESTIMATORS

    return [{"name": name, "params": [p.to_dict() for p in cls.PARAMS], "doc": (cls.__doc__ or "").strip()}
            for name, cls in Q_ESTIMATORS.items()]


# -- scoring -----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class StepScores:
    """Per-step values of one trajectory, t = 0..T-1."""

    delta_q: np.ndarray = field(repr=False)
    radical: np.ndarray = field(repr=False)
    importance: np.ndarray = field(repr=False)
    values: np.ndarray = field(repr=False)  # V(o_0..o_T), T+1 entries
    q: np.ndarray = field(repr=False)  # (T, K)
    probs: np.ndarray = field(repr=False)  # (T+1, K)


@dataclass(eq=False)
class DatasetScores:
    """I_tau for every trajectory of a dataset, in dataset order, and the per-step values."""

    choice: MetricChoice
    episode_ids: np.ndarray
    importance: np.ndarray
    steps: dict[int, StepScores] = field(repr=False)
    q_record: dict = field(default_factory=dict)

    def importance_of(self, episode_id: int) -> float:
        return float(self.importance[list(self.episode_ids).index(int(episode_id))])


@dataclass
class _Inputs:
    """The arrays a radical term reads, under the names of xrl_core.metrics.radical.INPUT_NAMES."""

    q_t: np.ndarray
    a_t: np.ndarray
    r_t: np.ndarray
    v_t: np.ndarray
    probs_t: np.ndarray
    terminated: bool
    gamma: float
    v_range: tuple[float, float]


def aggregate_importance(step_importance: np.ndarray, how: str = "mean") -> float:
    """I_tau: the mean (default), sum or max of I(s_t, a_t) over a trajectory; 0 for an empty one."""
    x = np.asarray(step_importance, dtype=np.float64)
    if x.size == 0:
        return 0.0
    x = np.nan_to_num(x, nan=0.0, posinf=np.finfo(np.float64).max, neginf=0.0)
    return float({"mean": np.mean, "sum": np.sum, "max": np.max}[how](x))


class Scorer:
    """One metric over one dataset: the Q-estimator fitted once, then any trajectory scored.

    Build it with :meth:`fit`. It is not mutated afterwards, so a UI can share it between reruns.
    """

    def __init__(self, agent, dataset, choice: MetricChoice, outputs, estimator, q_all=None) -> None:
        from xrl_core.metrics.radical import get_radical

        self.agent = agent
        self.dataset = dataset
        self.choice = choice
        self.outputs = outputs
        self.estimator = estimator
        self.term = get_radical(choice.metric)
        self._q_all = q_all

    def with_metric(self, metric: str, metric_params: Mapping | None = None) -> "Scorer":
        """The same fitted Q-estimator under another radical term (no refit)."""
        c = self.choice
        choice = MetricChoice.make(metric, metric_params, c.q_estimator, c.q_params_dict, c.aggregate)
        return Scorer(self.agent, self.dataset, choice, self.outputs, self.estimator, self._q_all)

    def _dataset_q(self) -> np.ndarray | None:
        if self._q_all is None and self.estimator.obs_only:
            # One batched call for every observation of the dataset, then sliced per trajectory.
            self._q_all = self.estimator.q_observations(self.outputs.observations, self.outputs.values)
        return self._q_all

    @classmethod
    def fit(cls, agent, dataset, choice: MetricChoice, outputs=None) -> "Scorer":
        from xrl_core.metrics.q_estimators import compute_agent_outputs, make_q_estimator

        if len(dataset) == 0:
            raise DatasetError("the dataset holds no episodes; collect some first")
        if choice.q_estimator == "lookahead" and dataset.total_steps > LOOKAHEAD_STEP_LIMIT:
            raise InvalidParameterError(
                f"the lookahead Q-estimator branches every action at every step; this dataset has"
                f" {dataset.total_steps} steps (limit {LOOKAHEAD_STEP_LIMIT} here), which takes minutes."
                " Choose the tabular estimator to rank a whole dataset"
            )
        if outputs is None:
            key = agent_outputs_key(agent, dataset)
            outputs = compute_agent_outputs(agent, dataset.trajectories, cache_key=key)
        estimator = make_q_estimator(choice.q_estimator, choice.q_params_dict).fit(agent, dataset, outputs)
        return cls(agent, dataset, choice, outputs, estimator)

    def _step_scores(self, traj: Trajectory, v_t: np.ndarray, probs: np.ndarray, q_t: np.ndarray | None = None) -> StepScores:
        from xrl_core.metrics.q_estimators import action_indices
        from xrl_core.metrics.radical import delta_q

        spec = self.agent.spec
        if q_t is None:
            q_t = self.estimator.q_trajectory(traj, v_t)
        a_t = action_indices(spec, traj.actions)
        inputs = _Inputs(q_t=q_t, a_t=a_t, r_t=np.asarray(traj.rewards, np.float64), v_t=v_t,
                         probs_t=probs[:-1], terminated=bool(traj.terminated), gamma=self.estimator.gamma,
                         v_range=self.outputs.v_range)
        dq = delta_q(q_t) if len(q_t) else np.zeros(0)
        radical = np.asarray(self.term(inputs, self.choice.metric_params_dict), np.float64)
        importance = np.nan_to_num(dq * radical, nan=0.0)
        return StepScores(dq, radical, importance, np.asarray(v_t, np.float64), np.asarray(q_t, np.float64),
                          np.asarray(probs, np.float64))

    def score_dataset(self, progress: ProgressFn | None = None) -> DatasetScores:
        trajs = self.dataset.trajectories
        out = self.outputs
        q_all = self._dataset_q()
        steps: dict[int, StepScores] = {}
        imp = np.zeros(len(trajs))
        for i, traj in enumerate(trajs):
            rows = out.rows(i)
            v_t, probs = out.values[rows], out.probs[rows]
            q_t = q_all[rows][:-1] if q_all is not None else None
            s = self._step_scores(traj, v_t, probs, q_t)
            steps[traj.episode_id] = s
            imp[i] = aggregate_importance(s.importance, self.choice.aggregate)
            if progress:
                progress(i + 1, len(trajs))
        return DatasetScores(self.choice, np.array([t.episode_id for t in trajs]), imp, steps, self.estimator.record())

    def score_trajectory(self, traj: Trajectory) -> StepScores:
        """Per-step values of any trajectory of this env (e.g. a counterfactual branch)."""
        obs = np.asarray(traj.observations, np.float32)
        v_t = np.asarray(self.agent.values(obs), np.float64).reshape(-1)
        probs = np.asarray(self.agent.action_probs(obs), np.float64)
        return self._step_scores(traj, v_t, probs)

    def trajectory_importance(self, traj: Trajectory) -> float:
        return aggregate_importance(self.score_trajectory(traj).importance, self.choice.aggregate)


def agent_outputs_key(agent, dataset) -> str:
    from xrl_core.cache import content_key

    return content_key("agent-outputs", agent.sha256, agent.env_id, dataset.content_key())


# -- ranking -----------------------------------------------------------------------------------
RANKING_COLUMNS = ("rank", "episode_id", "importance", "return", "length", "success", "outcome",
                   "collected_at_timestep", "source", "seed")


def ranking_records(dataset, scores: DatasetScores) -> list[dict]:
    """One row per trajectory, sorted by importance (descending; ties by episode id)."""
    spec = get_env_spec(dataset.env_id)
    by_id = {t.episode_id: t for t in dataset.trajectories}
    order = sorted(range(len(scores.episode_ids)), key=lambda i: (-scores.importance[i], int(scores.episode_ids[i])))
    rows = []
    for rank, i in enumerate(order, start=1):
        t = by_id[int(scores.episode_ids[i])]
        rows.append({
            "rank": rank,
            "episode_id": t.episode_id,
            "importance": float(scores.importance[i]),
            "return": t.episode_return,
            "length": t.length,
            "success": spec.is_success(t.episode_return, t.terminated),
            "outcome": spec.outcome(t.terminated, t.truncated, float(t.rewards[-1]) if t.length else 0.0),
            "collected_at_timestep": t.collected_at_timestep,
            "source": t.source,
            "seed": t.seed,
        })
    return rows


def outcome_key(spec: EnvSpec, ret: float, length: int) -> tuple:
    """Sort key for "best outcome first": highest return, then shortest length."""
    return (-float(ret), int(length))


def paper_pick(rows: Sequence[dict], top_k: int, spec: EnvSpec | None = None) -> dict:
    """The paper's selection: among the top-k rows by importance, the best outcome
    (highest return, then shortest length)."""
    if not rows:
        raise DatasetError("no trajectories to choose from")
    if top_k < 1:
        raise InvalidParameterError(f"top-k must be at least 1, got {top_k}")
    top = list(rows[: int(top_k)])
    return min(top, key=lambda r: (-float(r["return"]), int(r["length"]), int(r["rank"])))


def critical_steps(step_importance: np.ndarray, m: int) -> list[int]:
    """The m steps with the highest I(s_t, a_t), most important first (ties: earlier step first)."""
    imp = np.nan_to_num(np.asarray(step_importance, np.float64), nan=-np.inf)
    order = np.argsort(-imp, kind="stable")
    return [int(t) for t in order[: max(0, int(m))]]


def step_records(traj: Trajectory, s: StepScores, spec: EnvSpec, critical: Sequence[int] = ()) -> list[dict]:
    """One row per step: action, reward, V, dQ, R, I and whether it is a critical state."""
    from xrl_core.metrics.q_estimators import action_indices

    crit = {int(t): i + 1 for i, t in enumerate(critical)}
    idx = action_indices(spec, traj.actions)
    cum = np.cumsum(traj.rewards)
    return [{
        "step": t,
        "action": spec.action_names[int(idx[t])],
        "reward": float(traj.rewards[t]),
        "return_so_far": float(cum[t]),
        "value": float(s.values[t]),
        "delta_q": float(s.delta_q[t]),
        "radical": float(s.radical[t]),
        "importance": float(s.importance[t]),
        "critical_rank": crit.get(t),
    } for t in range(traj.length)]


# -- comparing metrics (the paper's tables) ----------------------------------------------------
def metric_variants() -> list[tuple[str, dict]]:
    """Every radical term once with its defaults; ``kl`` once per reference distribution."""
    from xrl_core.metrics.radical import RADICALS

    out = []
    for name, term in RADICALS.items():
        primary = next((p for p in term.params if p.name == term.primary), None)
        if primary is not None and primary.choices:
            out.extend((name, {primary.name: c}) for c in primary.choices)
        else:
            out.append((name, {}))
    return out


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); 0 when either side is constant."""
    from scipy.stats import rankdata

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2:
        return 0.0
    rx, ry = rankdata(x), rankdata(y)
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


@dataclass(eq=False)
class Comparison:
    """Per metric: the top-k summary row, and I_tau of every trajectory (for the chart)."""

    rows: list[dict]
    importance: dict[str, np.ndarray] = field(repr=False)  # label -> I_tau in dataset order
    episode_ids: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)
    lengths: np.ndarray = field(repr=False)
    top_k: int = DEFAULT_TOP_K

    def picks(self) -> list[dict]:
        """Long-form rows (metric, episode_id, return, length, importance, in_top_k, chosen) for charts."""
        out = []
        for row in self.rows:
            label = row["metric"]
            imp = self.importance[label]
            order = sorted(range(len(imp)), key=lambda i: (-imp[i], int(self.episode_ids[i])))
            rank = {i: r + 1 for r, i in enumerate(order)}
            for i in range(len(imp)):
                out.append({"metric": label, "episode_id": int(self.episode_ids[i]), "return": float(self.returns[i]),
                            "length": int(self.lengths[i]), "importance": float(imp[i]), "rank": rank[i],
                            "in_top_k": rank[i] <= self.top_k, "chosen": int(self.episode_ids[i]) == row["chosen_episode"]})
        return out


def compare_metrics(agent, dataset, q_estimator: str = DEFAULT_Q_ESTIMATOR, q_params: Mapping | None = None,
                    top_k: int = DEFAULT_TOP_K, aggregate: str = "mean", progress: ProgressFn | None = None) -> Comparison:
    """Every metric over the dataset with one Q-estimator: the paper's top-k table and more."""
    spec = get_env_spec(dataset.env_id)
    returns, lengths = dataset.returns(), dataset.lengths()
    success = np.array([spec.is_success(t.episode_return, t.terminated) for t in dataset.trajectories])
    paper = PAPER_TOP5.get(dataset.env_id, {})
    variants = metric_variants()
    base = Scorer.fit(agent, dataset, MetricChoice.make(variants[0][0], variants[0][1], q_estimator, q_params, aggregate))
    rows, importance = [], {}
    for n, (name, params) in enumerate(variants):
        scorer = base.with_metric(name, params)
        choice = scorer.choice
        scores = scorer.score_dataset()
        ranked = ranking_records(dataset, scores)
        top = ranked[:top_k]
        idx = [list(scores.episode_ids).index(r["episode_id"]) for r in top]
        chosen = paper_pick(ranked, top_k, spec)
        row = {
            "metric": choice.label,
            "top_k_mean_length": float(np.mean(lengths[idx])),
            "top_k_mean_return": float(np.mean(returns[idx])),
            "top_k_success_rate": float(np.mean(success[idx])),
            "spearman_importance_return": spearman(scores.importance, returns),
            "chosen_episode": int(chosen["episode_id"]),
            "chosen_return": float(chosen["return"]),
            "chosen_length": int(chosen["length"]),
        }
        if name in paper and not params:
            row["paper_top5_mean_length"], row["paper_top5_mean_return"] = paper[name]
        rows.append(row)
        importance[choice.label] = scores.importance
        if progress:
            progress(n + 1, len(variants))
    return Comparison(rows, importance, np.array([t.episode_id for t in dataset.trajectories]), returns, lengths, top_k)


# -- counterfactuals ---------------------------------------------------------------------------
BRANCH_COLUMNS = ("step", "action_name", "return", "return_change", "length", "length_change", "outcome",
                  "success", "importance", "compared")


def branch_records(result) -> list[dict]:
    """One row per branch with its change against the original and worse/equal/better by return."""
    orig_r = float(result.original["return"])
    orig_l = int(result.original["length"])
    tol = float(result.config.get("equal_tol", 1e-6))
    rows = []
    for b in result.branches:
        diff = b.episode_return - orig_r
        rows.append({
            "step": b.step,
            "action_name": b.action_name,
            "sample": b.sample,
            "return": b.episode_return,
            "return_change": diff,
            "length": b.length,
            "length_change": b.length - orig_l,
            "outcome": b.outcome,
            "success": b.success,
            "importance": b.importance,
            "compared": "equal" if abs(diff) <= tol else ("better" if diff > 0 else "worse"),
        })
    return rows


def distribution_records(result) -> list[dict]:
    """Returns and lengths of the original and every branch, long form, for the paper's Figures 2-4."""
    out = [{"path": "original", "step": None, "action_name": "as the agent played",
            "return": float(result.original["return"]), "length": int(result.original["length"]), "original": True}]
    for b in result.branches:
        out.append({"path": f"step {b.step}: {b.action_name}", "step": b.step, "action_name": b.action_name,
                    "return": b.episode_return, "length": b.length, "original": False})
    return out


def what_if_sentences(result, spec: EnvSpec, step: int) -> list[str]:
    """One plain sentence per branch from ``step``, for readers who do not know RL."""
    orig = float(result.original["return"])
    out = []
    for b in result.branches_at(step):
        diff = b.episode_return - orig
        if abs(diff) <= float(result.config.get("equal_tol", 1e-6)):
            change = "exactly the same score"
        else:
            change = f"{abs(diff):.0f} points {'more' if diff > 0 else 'fewer'} than what really happened"
        out.append(f"Had it chosen **{b.action_name}** instead, the episode would have ended "
                   f"**{b.outcome}** after {b.length} steps with a score of {b.episode_return:.0f}: {change}.")
    return out


ENV_STORIES = {
    "LunarLander-v3": ("a small spacecraft must land gently on the pad between the two flags. It earns points for "
                       "moving towards the pad and slowing down, +100 for coming to rest and -100 for crashing; "
                       "firing engines costs a little. A score of 200 or more counts as a successful landing."),
    "LunarLanderContinuous-v3": ("a small spacecraft must land gently between the two flags, steering with two "
                                 "throttles. Coming to rest earns +100, crashing costs 100; 200 points or more is a "
                                 "successful landing."),
    "Acrobot-v1": ("a two-link arm hangs from a bar; by pushing at the elbow the agent must swing the tip above "
                   "the line. Every step costs one point, so a shorter episode is a better one."),
}


def env_story(env_id: str) -> str:
    spec = get_env_spec(env_id)
    return ENV_STORIES.get(env_id, spec.description)


def pick_sentence(row: dict, n_episodes: int, top_k: int, spec: EnvSpec) -> str:
    return (f"The agent's {n_episodes} recorded episodes were each scored by how decisive their moments were. "
            f"Of the {min(top_k, n_episodes)} most decisive ones, episode {row['episode_id']} went best: it ended "
            f"**{row['outcome']}** after {row['length']} steps with a score of {row['return']:.0f}"
            + (" (a success)." if row["success"] else " (not a success)."))


# -- exports -----------------------------------------------------------------------------------
def records_csv(records: Sequence[Mapping], columns: Sequence[str] | None = None) -> bytes:
    """CSV bytes of a list of flat dicts (column order from ``columns`` or the first record)."""
    import csv

    buf = io.StringIO()
    cols = list(columns) if columns else (list(records[0]) if records else [])
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in records:
        writer.writerow({k: _csv_value(r.get(k)) for k in cols})
    return buf.getvalue().encode()


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def to_json_bytes(obj) -> bytes:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, (np.floating,)):
            return float(o)
        if isinstance(o, (np.bool_,)):
            return bool(o)
        return str(o)

    return json.dumps(obj, indent=2, default=default).encode()


def ranking_export(dataset, scores: DatasetScores, top_k: int) -> dict:
    rows = ranking_records(dataset, scores)
    return {"env_id": dataset.env_id, "dataset": str(dataset.path) if dataset.path else None,
            "choice": scores.choice.to_dict(), "q_estimator": scores.q_record, "top_k": top_k,
            "chosen": paper_pick(rows, top_k) if rows else None, "trajectories": rows}


# -- uploads -----------------------------------------------------------------------------------
PARQUET_MAGIC = b"PAR1"


def check_parquet_bytes(name: str, data: bytes) -> None:
    """Refuse anything that is not a Parquet file before it touches a reader (never a pickle)."""
    if not name.lower().endswith(".parquet"):
        raise DatasetError(f"{name!r} is not a .parquet file; datasets are accepted as Parquet only (never pickle),"
                           " as written by `xrl collect`")
    if len(data) < 12 or data[:4] != PARQUET_MAGIC or data[-4:] != PARQUET_MAGIC:
        raise DatasetError(f"{name!r} does not look like a Parquet file (no PAR1 marker); it may be truncated or"
                           " another format. Write datasets with `xrl collect`")


def check_upload_size(name: str, n_bytes: int, limit_mb: float) -> None:
    if n_bytes > limit_mb * 1024 * 1024:
        raise InvalidParameterError(f"{name!r} is {n_bytes / 1024 / 1024:.1f} MB; the limit here is {limit_mb:g} MB")


def frozen_label(collected_at_timestep: int) -> str:
    return "frozen policy" if collected_at_timestep == FROZEN_POLICY else str(collected_at_timestep)
