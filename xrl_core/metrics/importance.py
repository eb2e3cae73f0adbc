"""State and trajectory importance, ranking, and the paper's selection rule.

``I(s_t, a_t) = dQ(s_t) * R(s_t, a_t)`` for every step; the trajectory importance ``I_tau`` is their
mean (``sum`` and ``max`` are offered). A :class:`Scorer` binds an agent, a dataset and a fitted
Q-estimator once; it then scores any metric over the whole dataset (:meth:`Scorer.score_dataset`)
or one trajectory, from the dataset or new, e.g. a counterfactual branch
(:meth:`Scorer.score_trajectory`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from xrl_core.data.trajectory import Trajectory
from xrl_core.envs.spec import EnvSpec, get_env_spec
from xrl_core.foundations.cache import content_key
from xrl_core.foundations.errors import (
    DatasetError,
    InvalidParameterError,
    SpaceMismatchError,
    TrajectoryNotFoundError,
    XRLError,
)
from xrl_core.foundations.progress import ProgressFn
from xrl_core.metrics.q_estimators import (
    AgentOutputs,
    QEstimator,
    action_indices,
    compute_agent_outputs,
    make_q_estimator,
)
from xrl_core.metrics.radical import RADICALS, RadicalTerm, delta_q

AGGREGATES = ("mean", "sum", "max")
DEFAULT_METRIC = "v_goal"
DEFAULT_TOP_K = 5


# -- metric specs -----------------------------------------------------------------------------
@dataclass(frozen=True)
class MetricSpec:
    """A radical term by name with every parameter resolved (defaults filled in, values checked)."""

    name: str
    params: tuple[tuple[str, object], ...] = ()

    @classmethod
    def of(cls, name: str, params: Mapping | None = None) -> "MetricSpec":
        term = RADICALS[name]
        return cls(name, tuple(term.resolve(params).items()))

    @classmethod
    def parse(cls, text: "str | MetricSpec", params: Mapping | None = None) -> "MetricSpec":
        """``"v_goal"``, ``"kl:gaussian"`` (the metric's primary parameter) or ``"kl:reference=beta,beta_a=2"``.

        ``params`` are applied over what the text sets.
        """
        if isinstance(text, MetricSpec):
            return cls.of(text.name, {**text.param_dict, **(params or {})})
        name, _, rest = str(text).partition(":")
        term = RADICALS[name.strip()]
        given: dict = {}
        for part in filter(None, (p.strip() for p in rest.split(","))):
            key, sep, value = part.partition("=")
            if sep:
                given[key.strip()] = value.strip()
            elif term.primary:
                given[term.primary] = key
            else:
                raise InvalidParameterError(
                    f"metric {term.name!r} has no primary parameter; write {term.name}:NAME=VALUE"
                    f" (its parameters: {', '.join(p.name for p in term.params) or 'none'})"
                )
        given.update(params or {})
        return cls.of(term.name, given)

    @property
    def term(self) -> RadicalTerm:
        return RADICALS[self.name]

    @property
    def param_dict(self) -> dict:
        return dict(self.params)

    @property
    def label(self) -> str:
        """The name, with the parameters that differ from their defaults: ``kl:gaussian``, ``v_goal:eps=0.1``."""
        term = self.term
        defaults = {p.name: p.default for p in term.params}
        parts = []
        for key, value in self.params:
            if value == defaults.get(key):
                continue
            text = format(value, "g") if isinstance(value, float) else str(value)
            parts.append(text if key == term.primary else f"{key}={text}")
        return self.name + (":" + ",".join(parts) if parts else "")

    def to_dict(self) -> dict:
        return {"name": self.name, "label": self.label, "params": self.param_dict}


def report_metrics() -> list[MetricSpec]:
    """Every registered metric at its defaults, ``kl`` once per reference distribution, and each
    term's declared ``report_variants`` (``v_goal:final=last_nonterminal``, ``v_goal:final=median_success``)."""
    specs = []
    for name, term in RADICALS.items():
        choices = next((p.choices for p in term.params if p.name == term.primary and p.choices), None)
        if choices:
            specs.extend(MetricSpec.of(name, {term.primary: c}) for c in choices)
        else:
            specs.append(MetricSpec.of(name))
        specs.extend(MetricSpec.of(name, variant) for variant in term.report_variants)
    return specs


# -- per-trajectory arrays --------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class StepInputs:
    """What the radical terms read for one trajectory (see xrl_core.metrics.radical)."""

    episode_id: int
    q_t: np.ndarray = field(repr=False)  # (T, K)
    a_t: np.ndarray = field(repr=False)  # (T,) action or grid index
    r_t: np.ndarray = field(repr=False)  # (T,)
    v_t: np.ndarray = field(repr=False)  # (T+1,)
    probs_t: np.ndarray = field(repr=False)  # (T, K)
    terminated: bool
    truncated: bool
    gamma: float
    v_range: tuple[float, float]  # V over the whole dataset, for v_norm
    # median |V(o_T)| over the dataset's successful episodes, for v_goal:final=median_success
    v_final_success_median: float = float("nan")

    @functools.cached_property
    def delta_q(self) -> np.ndarray:
        """dQ(s_t) = max_k Q - min_k Q, shape (T,); the same for every metric, so computed once."""
        return delta_q(self.q_t)

    @property
    def T(self) -> int:
        return int(self.q_t.shape[0])

    @property
    def K(self) -> int:
        return int(self.q_t.shape[1])

    def __repr__(self) -> str:
        return (f"StepInputs(episode_id={self.episode_id}, T={self.T}, K={self.K}, q_t={self.q_t.shape},"
                f" v_t={self.v_t.shape}, probs_t={self.probs_t.shape}, gamma={self.gamma})")


def trajectory_importance(importance_t: np.ndarray, aggregate: str = "mean") -> float:
    """I_tau: the mean (default), sum or max of I(s_t, a_t); 0 for an episode without steps."""
    if aggregate not in AGGREGATES:
        raise InvalidParameterError(f"aggregate must be one of {', '.join(AGGREGATES)}; got {aggregate!r}")
    x = np.asarray(importance_t, np.float64)
    if x.size == 0:
        return 0.0
    return float({"mean": np.mean, "sum": np.sum, "max": np.max}[aggregate](x))


@dataclass(frozen=True, eq=False)
class TrajectoryScore:
    """Per-step dQ, R and I of one trajectory under one metric, and its I_tau."""

    episode_id: int
    metric: MetricSpec
    aggregate: str
    inputs: StepInputs = field(repr=False)
    delta_q: np.ndarray = field(repr=False)  # (T,)
    radical: np.ndarray = field(repr=False)  # (T,)
    importance: np.ndarray = field(repr=False)  # (T,)
    trajectory_importance: float
    episode_return: float
    length: int
    success: bool
    collected_at_timestep: int = -1

    def steps(self, spec: EnvSpec, actions=None) -> list[dict]:
        """One dict per step: t, action (as the env took it), action_index, reward, value, probs, q, delta_q, radical, importance."""
        inp = self.inputs
        out = []
        for t in range(inp.T):
            if actions is not None:
                a = actions[t]
                action = np.asarray(a, np.float64).tolist() if spec.is_continuous else int(a)
            else:
                action = int(inp.a_t[t])
            out.append({
                "t": t,
                "action": action,
                "action_index": int(inp.a_t[t]),
                "reward": float(inp.r_t[t]),
                "value": float(inp.v_t[t]),
                "probs": inp.probs_t[t].tolist(),
                "q": inp.q_t[t].tolist(),
                "delta_q": float(self.delta_q[t]),
                "radical": float(self.radical[t]),
                "importance": float(self.importance[t]),
            })
        return out

    def critical_steps(self, m: int) -> np.ndarray:
        """The m steps of highest I(s_t, a_t), most important first (ties: earlier step first)."""
        order = np.lexsort((np.arange(len(self.importance)), -self.importance))
        return order[: max(int(m), 0)]


def score_inputs(inputs: StepInputs, metric: "MetricSpec | str" = DEFAULT_METRIC, params: Mapping | None = None,
                 aggregate: str = "mean") -> tuple[MetricSpec, np.ndarray, np.ndarray, np.ndarray, float]:
    """(metric, dQ, R, I, I_tau) for one trajectory's arrays; pure, no agent needed."""
    # A MetricSpec is already resolved; re-validating it for each of thousands of trajectories costs.
    spec = metric if isinstance(metric, MetricSpec) and not params else MetricSpec.parse(metric, params)
    dq = inputs.delta_q
    radical = np.asarray(spec.term(inputs, spec.params, resolved=True), np.float64)
    if radical.shape != dq.shape:
        # A plugin's term is user code: its mistake is one clear line, not a traceback.
        raise XRLError(f"metric {spec.name} returned shape {radical.shape}, expected {dq.shape}: a radical term"
                       " returns one value per step t = 0..T-1 (v_t has T+1 rows, o_0..o_T); fix the term")
    importance = dq * radical
    if not np.all(np.isfinite(importance)):
        raise XRLError(f"metric {spec.label} gave non-finite importance for episode {inputs.episode_id};"
                       " the agent's values or the Q-estimates are not finite")
    return spec, dq, radical, importance, trajectory_importance(importance, aggregate)


def trajectory_score(env_spec: EnvSpec, traj: Trajectory, inputs: StepInputs, metric: "MetricSpec | str" = DEFAULT_METRIC,
                     params: Mapping | None = None, aggregate: str = "mean") -> TrajectoryScore:
    """One trajectory's :class:`TrajectoryScore` from its inputs (what :meth:`Scorer.score_trajectory` returns)."""
    spec, dq, radical, importance, i_tau = score_inputs(inputs, metric, params, aggregate)
    return TrajectoryScore(
        episode_id=traj.episode_id, metric=spec, aggregate=aggregate, inputs=inputs, delta_q=dq,
        radical=radical, importance=importance, trajectory_importance=i_tau,
        episode_return=traj.episode_return, length=traj.length,
        success=env_spec.is_success(traj.episode_return, traj.terminated),
        collected_at_timestep=traj.collected_at_timestep,
    )


# -- ranking ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RankedTrajectory:
    rank: int  # 1 = most important
    episode_id: int
    importance: float
    episode_return: float
    length: int
    success: bool
    collected_at_timestep: int = -1

    def to_dict(self) -> dict:
        return {"rank": self.rank, "episode_id": self.episode_id, "importance": self.importance,
                "return": self.episode_return, "length": self.length, "success": self.success,
                "collected_at_timestep": self.collected_at_timestep}


def rank_order(importance: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
    """Indices sorting by importance, descending; ties go to the lower episode id."""
    importance = np.asarray(importance, np.float64)
    if not np.all(np.isfinite(importance)):
        raise XRLError("a ranking received non-finite importance values; refusing to rank them")
    return np.lexsort((np.asarray(episode_ids), -importance))


def select_best(ranked: list[RankedTrajectory], k: int = DEFAULT_TOP_K) -> RankedTrajectory:
    """The paper's rule: among the top-k, the best outcome (highest return, then shortest, then higher rank)."""
    if not ranked:
        raise DatasetError("nothing to select from: the dataset has no trajectories")
    if k < 1:
        raise InvalidParameterError(f"k must be at least 1; got {k}")
    top = ranked[:k]
    return min(top, key=lambda r: (-r.episode_return, r.length, r.rank))


@dataclass(eq=False)
class DatasetScores:
    """Every trajectory of a dataset scored under one metric."""

    env_id: str
    metric: MetricSpec
    aggregate: str
    scores: list[TrajectoryScore] = field(repr=False)
    record: dict = field(default_factory=dict, repr=False)  # Q-estimator, agent, dataset

    def __len__(self) -> int:
        return len(self.scores)

    @property
    def episode_ids(self) -> np.ndarray:
        return np.array([s.episode_id for s in self.scores], np.int64)

    @property
    def importance(self) -> np.ndarray:
        return np.array([s.trajectory_importance for s in self.scores], np.float64)

    @property
    def returns(self) -> np.ndarray:
        return np.array([s.episode_return for s in self.scores], np.float64)

    @property
    def lengths(self) -> np.ndarray:
        return np.array([s.length for s in self.scores], np.int64)

    @property
    def success(self) -> np.ndarray:
        return np.array([s.success for s in self.scores], bool)

    def dq_zero_counts(self) -> tuple[int, int]:
        """(steps with dQ = 0, steps) over every trajectory (:func:`baselines.dq_coverage`)."""
        return (sum(int(np.count_nonzero(s.delta_q == 0)) for s in self.scores),
                sum(len(s.delta_q) for s in self.scores))

    def by_id(self, episode_id: int) -> TrajectoryScore:
        for s in self.scores:
            if s.episode_id == int(episode_id):
                return s

        raise TrajectoryNotFoundError(f"episode {episode_id} is not in these scores ({len(self)} episodes)")

    def ranking(self) -> list[RankedTrajectory]:
        """All trajectories by I_tau, descending."""
        order = rank_order(self.importance, self.episode_ids)
        return [
            RankedTrajectory(rank=i + 1, episode_id=s.episode_id, importance=s.trajectory_importance,
                             episode_return=s.episode_return, length=s.length, success=s.success,
                             collected_at_timestep=s.collected_at_timestep)
            for i, s in enumerate(self.scores[j] for j in order)
        ]

    def top(self, k: int = DEFAULT_TOP_K) -> list[RankedTrajectory]:
        return self.ranking()[:k]

    def select(self, k: int = DEFAULT_TOP_K) -> RankedTrajectory:
        """The trajectory the paper would explain: best outcome among the top-k."""
        return select_best(self.ranking(), k)


# -- dataset-level V(s_final) ------------------------------------------------------------------
def v_final_reference(spec: EnvSpec, trajectories, outputs: AgentOutputs) -> dict:
    """The dataset-level denominator of ``v_goal:final=median_success``, and where it came from.

    ``success_median`` is the median of |V(o_T)| over the dataset's successful episodes
    (``EnvSpec.is_success``). A dataset without a success falls back to the median |V(o_T)| over all
    its episodes (``source`` says which), and an empty one to 1.
    """
    trajectories = list(trajectories)
    if not trajectories:
        return {"success_median": 1.0, "source": "empty dataset", "successes": 0}
    v_final = np.abs(outputs.values[np.asarray(outputs.offsets[1:]) - 1])
    success = np.array([spec.is_success(t.episode_return, t.terminated) for t in trajectories], bool)
    return v_final_summary(v_final, success)


def v_final_summary(v_final: np.ndarray, success: np.ndarray) -> dict:
    """:func:`v_final_reference` from each episode's |V(o_T)| and success flag (dataset order)."""
    if len(v_final) == 0:
        return {"success_median": 1.0, "source": "empty dataset", "successes": 0}
    if success.any():
        return {"success_median": float(np.median(v_final[success])), "source": "successful episodes",
                "successes": int(success.sum())}
    return {"success_median": float(np.median(v_final)), "source": "all episodes (no successful one)", "successes": 0}


def assemble_inputs(spec: EnvSpec, traj: Trajectory, q_t, v_t, probs_t, gamma: float, v_range: tuple[float, float],
                    v_final_success_median: float) -> StepInputs:
    """One trajectory's :class:`StepInputs` from its Q, V and pi rows and the dataset-level constants."""
    return StepInputs(
        episode_id=traj.episode_id,
        q_t=np.asarray(q_t, np.float64),
        a_t=action_indices(spec, traj.actions),
        r_t=np.asarray(traj.rewards, np.float64),
        v_t=np.asarray(v_t, np.float64),
        probs_t=np.asarray(probs_t, np.float64),
        terminated=bool(traj.terminated),
        truncated=bool(traj.truncated),
        gamma=gamma,
        v_range=v_range,
        v_final_success_median=v_final_success_median,
    )


# -- the scorer -------------------------------------------------------------------------------
class Scorer:
    """An agent, a dataset and a fitted Q-estimator, ready to score any metric.

    ``q_estimator`` is a registered name (``tabular``, ``lookahead``, ``native``) or an estimator
    instance (fitted here). V and pi of every dataset observation come from one batched agent pass,
    cached on disk per (agent file hash, dataset content key) when the agent has a file hash, or
    are given as ``outputs`` (rows in the dataset's order; the half-sample intervals reuse one pass).
    ``executor`` (:mod:`xrl_core.engines.executors`) is where a branching estimator runs its branches.
    """

    def __init__(self, agent, dataset, q_estimator: "str | QEstimator" = "tabular", q_params: Mapping | None = None,
                 progress: ProgressFn | None = None, outputs: AgentOutputs | None = None, executor=None) -> None:
        agent_env = getattr(getattr(agent, "spec", None), "id", None)
        if agent_env != dataset.env_id:
            raise SpaceMismatchError(
                f"the agent is for {agent_env} but the dataset holds episodes of {dataset.env_id};"
                " pass an agent and a dataset of the same env"
            )
        self.agent = agent
        self.dataset = dataset
        self.spec = get_env_spec(dataset.env_id)
        self._dataset_key = dataset.content_key()
        if outputs is None:
            sha = getattr(agent, "sha256", None)
            cache_key = None
            if sha:
                # "float64": V and pi from the float64 copy of the networks (agents module doc); the
                # float32 ones cached before differ in the fifth digit and are never read.
                cache_key = content_key("agent-outputs", "float64", sha, self._dataset_key, self.spec.n_actions,
                                        self.spec.action_grid)
            outputs = compute_agent_outputs(agent, dataset.trajectories, cache_key=cache_key)
        elif len(outputs.offsets) != len(dataset.trajectories) + 1:
            raise ValueError("outputs do not match the dataset's trajectories")
        self.outputs: AgentOutputs = outputs
        self.v_final = v_final_reference(self.spec, dataset.trajectories, self.outputs)
        if isinstance(q_estimator, QEstimator):
            if q_params:
                raise InvalidParameterError("give q_params to make_q_estimator, not with an estimator instance")
            self.estimator = q_estimator
        else:
            self.estimator = make_q_estimator(q_estimator, q_params)
        if executor is not None:  # where a branching estimator (lookahead) runs its branches
            self.estimator.executor = executor
        self.estimator.fit(agent, dataset, self.outputs)
        self._index = {t.episode_id: i for i, t in enumerate(dataset.trajectories)}
        self._inputs: dict[int, StepInputs] = {}
        self._progress = progress

    @property
    def gamma(self) -> float:
        return self.estimator.gamma

    @property
    def v_range(self) -> tuple[float, float]:
        return self.outputs.v_range

    def record(self) -> dict:
        """What every result of this scorer depends on."""
        return {
            "env_id": self.spec.id,
            "agent_sha256": getattr(self.agent, "sha256", None),
            "dataset": self._dataset_key,
            "dataset_path": str(self.dataset.path) if getattr(self.dataset, "path", None) else None,
            "q_estimator": self.estimator.record(),
            "v_range": list(self.v_range),
            "v_final": self.v_final,
            "action_grid": self.spec.action_grid.tolist() if self.spec.action_grid is not None else None,
        }

    # -- inputs ------------------------------------------------------------------------------
    def _dataset_index(self, traj: "Trajectory | int") -> int | None:
        if isinstance(traj, (int, np.integer)):
            if int(traj) not in self._index:
                self.dataset.by_id(int(traj))  # raises with the dataset's ids
            return self._index[int(traj)]
        i = self._index.get(traj.episode_id)
        if i is None:
            return None
        known = self.dataset.trajectories[i]
        same = known is traj or (
            known.seed == traj.seed and known.length == traj.length
            and np.array_equal(known.actions, traj.actions) and np.array_equal(known.observations, traj.observations)
        )
        return i if same else None

    def inputs(self, traj: "Trajectory | int", progress: ProgressFn | None = None) -> StepInputs:
        """The radical terms' arrays for a dataset trajectory (by id or object) or a new trajectory."""
        i = self._dataset_index(traj)
        if i is None:
            return self._new_inputs(traj, progress)
        if i not in self._inputs:
            if self.estimator.obs_only:
                self._fill_all_obs_only()
            else:
                self._inputs[i] = self._build(self.dataset.trajectories[i], self.outputs.values[self.outputs.rows(i)],
                                              self.outputs.probs[self.outputs.rows(i)], progress=progress)
        return self._inputs[i]

    def _fill_all_obs_only(self) -> None:
        out = self.outputs
        rows = out.transition_rows
        q_all = self.estimator.q_observations(out.observations[rows], out.values[rows])
        start = 0
        for i, traj in enumerate(self.dataset.trajectories):
            T = traj.length
            r = out.rows(i)
            self._inputs[i] = self._assemble(traj, q_all[start:start + T], out.values[r], out.probs[r][:-1])
            start += T

    def _fill_together(self, progress: ProgressFn | None = None) -> None:
        """The inputs of every dataset trajectory not built yet, in one call where the estimator plays
        several trajectories at once (``q_trajectories``: the rollout estimator's branches in one engine
        run, not one run a trajectory); ``progress`` in trajectories."""
        many = getattr(self.estimator, "q_trajectories", None)
        trajs = self.dataset.trajectories
        todo = [i for i in range(len(trajs)) if i not in self._inputs]
        if self.estimator.obs_only or many is None or len(todo) < 2:
            return
        report = None if progress is None else (lambda d, n: progress(d * len(todo) // max(n, 1), len(trajs)))
        for i, q in zip(todo, many([trajs[i] for i in todo], report)):
            rows = self.outputs.rows(i)
            self._inputs[i] = self._assemble(trajs[i], q, self.outputs.values[rows], self.outputs.probs[rows][:-1])

    def _new_inputs(self, traj: Trajectory, progress: ProgressFn | None) -> StepInputs:
        if traj.observations.shape[1:] != self.outputs.observations.shape[1:]:
            raise DatasetError(f"episode {traj.episode_id} has observations of shape {traj.observations.shape[1:]},"
                               f" not those of {self.spec.id}")
        obs = np.array(traj.observations, np.float32)  # a copy: torch warns on read-only (Arrow) buffers
        v = np.asarray(self.agent.values(obs), np.float64).reshape(-1)
        probs = np.asarray(self.agent.action_probs(obs), np.float64)
        return self._build(traj, v, probs, progress=progress)

    def _build(self, traj: Trajectory, v_t: np.ndarray, probs_all: np.ndarray, progress=None) -> StepInputs:
        q = self.estimator.q_trajectory(traj, v_t, progress=progress)
        return self._assemble(traj, q, v_t, probs_all[:-1])

    def _assemble(self, traj: Trajectory, q_t, v_t, probs_t) -> StepInputs:
        return assemble_inputs(self.spec, traj, q_t, v_t, probs_t, self.gamma, self.v_range,
                               self.v_final["success_median"])

    # -- scoring -----------------------------------------------------------------------------
    def score_trajectory(self, traj: "Trajectory | int", metric: "MetricSpec | str" = DEFAULT_METRIC,
                         params: Mapping | None = None, aggregate: str = "mean",
                         progress: ProgressFn | None = None) -> TrajectoryScore:
        """One trajectory (a dataset episode id, a dataset trajectory or a new one) under one metric."""
        if isinstance(traj, (int, np.integer)):
            traj_obj = self.dataset.by_id(int(traj))
        else:
            traj_obj = traj
        return trajectory_score(self.spec, traj_obj, self.inputs(traj_obj, progress=progress), metric, params, aggregate)

    def score_dataset(self, metric: "MetricSpec | str" = DEFAULT_METRIC, params: Mapping | None = None,
                      aggregate: str = "mean", progress: ProgressFn | None = None) -> DatasetScores:
        """Every trajectory of the dataset under one metric."""
        spec = MetricSpec.parse(metric, params)
        trajs = self.dataset.trajectories
        report = progress or self._progress
        self._fill_together(report)
        scores = []
        for i, traj in enumerate(trajs):
            scores.append(self.score_trajectory(traj, spec, aggregate=aggregate))
            if report is not None:
                report(i + 1, len(trajs))
        return DatasetScores(env_id=self.spec.id, metric=spec, aggregate=aggregate, scores=scores, record=self.record())

    def score_metrics(self, metrics=None, aggregate: str = "mean", progress: ProgressFn | None = None) -> dict[str, DatasetScores]:
        """Several metrics (default: :func:`report_metrics`), keyed by label; Q is computed once for all."""
        specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
        out = {}
        for j, spec in enumerate(specs):
            out[spec.label] = self.score_dataset(spec, aggregate=aggregate)
            if progress is not None:
                progress(j + 1, len(specs))
        return out


# -- one-call helpers -------------------------------------------------------------------------
def score_dataset(agent, dataset, metric: "MetricSpec | str" = DEFAULT_METRIC, params: Mapping | None = None,
                  q_estimator: "str | QEstimator" = "tabular", q_params: Mapping | None = None,
                  aggregate: str = "mean") -> DatasetScores:
    """Score every trajectory of ``dataset``; build a :class:`Scorer` instead to score several metrics."""
    return Scorer(agent, dataset, q_estimator, q_params).score_dataset(metric, params, aggregate)


def score_trajectory(agent, dataset, trajectory: "Trajectory | int", metric: "MetricSpec | str" = DEFAULT_METRIC,
                     params: Mapping | None = None, q_estimator: "str | QEstimator" = "tabular",
                     q_params: Mapping | None = None, aggregate: str = "mean") -> TrajectoryScore:
    """Score one trajectory, with the Q-estimator fitted on (and V range taken from) ``dataset``."""
    return Scorer(agent, dataset, q_estimator, q_params).score_trajectory(trajectory, metric, params, aggregate)
