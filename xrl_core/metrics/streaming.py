"""Scoring a dataset file too large to hold: passes over its Parquet row groups, a chunk of episodes at a time.

:func:`stream_scores` gives, for every metric asked, each trajectory's I_tau, return, length and
success, bit for bit what :meth:`Scorer.score_dataset` gives on the loaded file (a test checks
every metric on every bundled dataset, and a chunk of one episode). Memory holds one chunk of
episodes, one agent batch (:data:`AGENT_BATCH` observations) and the per-episode scalars; never
every step.

Some inputs of a step's score are dataset-wide (docs/SCALING.md, "Global quantities"), so the
file is read more than once:

1. **Summary pass**: V(o_t) of every observation, one agent batch at a time on the very batch
   boundaries of the in-memory pass (so every V is the same float), written to a temporary file
   (8 bytes a row); from it ``v_range`` (min and max V, for ``v_norm``), each episode's |V(o_T)|
   and success (for ``v_goal:final=median_success``, whose median needs the whole column of
   per-episode values: O(episodes), not O(steps)), each successful episode's part of the V-trend
   diagnostic (:func:`xrl_core.metrics.baselines.episode_value_trend`), the content key, and, for the ``tabular``
   estimator, a histogram of the high 16 bits of each observation dimension.
2. **Percentile pass** (``tabular`` without ``obs_range``): the low 16 bits inside the bins that hold
   the ranks the 1st and 99th percentiles interpolate between, so each order statistic is exact
   (a two-pass radix select), then numpy's linear interpolation between them.
3. **Table pass** (``tabular``): every transition's target ``r + gamma (1 - terminated) V(o')``
   added into its (cell, action) in dataset order, as the in-memory ``bincount`` adds them.
4. **Scoring pass**: pi(.|o_t) on the same batch boundaries, Q for the chunk, every metric.

``lookahead`` streams too (it is per trajectory); ``native`` asks the Q-network for a whole
dataset's transitions in one batch in memory, so its streamed batches could round differently:
it is refused here.
"""

from __future__ import annotations

import os
import tempfile
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.data.dataset.container import content_hasher, hash_trajectory
from xrl_core.data.dataset.stream import DEFAULT_CHUNK_EPISODES, DatasetStream
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import InvalidParameterError, SpaceMismatchError
from xrl_core.metrics import baselines as B
from xrl_core.metrics.agent_outputs import check_finite
from xrl_core.metrics.importance import (
    DEFAULT_TOP_K,
    MetricSpec,
    RankedTrajectory,
    TrajectoryScore,
    assemble_inputs,
    rank_order,
    score_inputs,
    select_best,
    v_final_summary,
)
from xrl_core.metrics.q_estimators import (
    QEstimator,
    TabularQ,
    make_q_estimator,
    td_targets,
)
from xrl_core.foundations.progress import ProgressFn
from xrl_core.data.trajectory import Trajectory

# compute_agent_outputs' batch: the streamed passes call the agent on exactly its batches.
AGENT_BATCH = 65536


# -- the result --------------------------------------------------------------------------------
@dataclass(eq=False)
class StreamedScores:
    """One metric over a whole file: per-trajectory scalars in file order (no per-step arrays).

    Answers what :class:`xrl_core.metrics.DatasetScores` answers about a ranking (``ranking``,
    ``top``, ``select``, the arrays), so :func:`xrl_core.explain.report.metric_row` reads it too.
    """

    env_id: str
    metric: MetricSpec
    aggregate: str
    episode_ids: np.ndarray = field(repr=False)
    importance: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)
    lengths: np.ndarray = field(repr=False)
    success: np.ndarray = field(repr=False)
    collected_at_timestep: np.ndarray = field(repr=False)
    v_final: np.ndarray = field(repr=False)  # |V(o_T)| per trajectory
    record: dict = field(default_factory=dict, repr=False)
    diagnostics: dict = field(default_factory=dict, repr=False)  # xrl_core.explain.report.v_diagnostics
    dq_zero_steps: int = 0  # steps with dQ = 0, and all steps (baselines.dq_coverage)
    steps: int = 0

    def dq_zero_counts(self) -> tuple[int, int]:
        return self.dq_zero_steps, self.steps

    def __len__(self) -> int:
        return len(self.episode_ids)

    def ranking(self) -> list[RankedTrajectory]:
        order = rank_order(self.importance, self.episode_ids)
        return [RankedTrajectory(rank=i + 1, episode_id=int(self.episode_ids[j]), importance=float(self.importance[j]),
                                 episode_return=float(self.returns[j]), length=int(self.lengths[j]),
                                 success=bool(self.success[j]), collected_at_timestep=int(self.collected_at_timestep[j]))
                for i, j in enumerate(order)]

    def top(self, k: int = DEFAULT_TOP_K) -> list[RankedTrajectory]:
        return self.ranking()[:k]

    def select(self, k: int = DEFAULT_TOP_K) -> RankedTrajectory:
        return select_best(self.ranking(), k)

    def export(self, pick_from: int = DEFAULT_TOP_K, top: int = 0, chunk_episodes: int | None = None) -> dict:
        """``xrl rank --stream --json``: the keys of :func:`xrl_core.explain.exports.ranking_export` that a
        streamed ranking has (no filter, no intervals)."""
        ranked = self.ranking()
        shown = ranked if top == 0 else ranked[:top]
        pick = self.select(pick_from)
        index = {int(e): i for i, e in enumerate(self.episode_ids)}
        pct = B.percentile_in(self.v_final)
        top_idx = [index[r.episode_id] for r in ranked[:pick_from]]
        spec = get_env_spec(self.env_id)
        v_diag = B.v_final_diagnostics(self.v_final, self.importance, top_idx)
        top = B.top_k_figures(self.returns, self.lengths, self.success, top_idx)
        chance = B.chance_distribution(self.returns, self.lengths, self.success, pick_from)
        return {
            "env_id": self.env_id, "dataset": self.record.get("dataset_path"), "episodes": len(self), "filter": None,
            "episodes_before_filter": len(self),
            "trajectories": [{**{k: v for k, v in r.to_dict().items()}, "v_final_abs": float(self.v_final[index[r.episode_id]]),
                              "v_final_percentile": float(pct[index[r.episode_id]])} for r in shown],
            "selected": {**pick.to_dict(), "rule": f"best return, then shortest, among the top {pick_from}"},
            "metric": self.metric.to_dict(), "aggregate": self.aggregate,
            "q_estimator": self.record.get("q_estimator"),
            "top_k": top.to_dict(),
            "baselines": B.baselines(spec, self.returns, self.lengths, self.success, self.episode_ids, pick_from,
                                     chance=chance),
            "against_chance": B.versus_chance(chance, top),
            "v_final": v_diag, "diagnostics": self.diagnostics or None,
            "q_coverage": B.dq_coverage(self.dq_zero_steps, self.steps), "intervals": None,
            "warning": v_diag["warning"],
            "streamed": {"chunk_episodes": chunk_episodes},
        }


# -- agent calls on the in-memory batch boundaries ----------------------------------------------
class _GridCalls:
    """``fn`` over the concatenation of every row fed, called on rows [0, B), [B, 2B), ... as one
    in-memory call over all rows would be, whatever the sizes of the pieces fed."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], batch: int = AGENT_BATCH) -> None:
        self.fn, self.batch = fn, batch
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._out: deque[np.ndarray] = deque()
        self.available = 0

    def feed(self, rows: np.ndarray) -> None:
        self._pending.append(rows)
        self._n_pending += len(rows)
        while self._n_pending >= self.batch:
            self._call(self.batch)

    def flush(self) -> None:
        if self._n_pending:
            self._call(self._n_pending)

    def _call(self, n: int) -> None:
        rows = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        head, rest = rows[:n], rows[n:]
        self._pending = [rest] if len(rest) else []
        self._n_pending = len(rest)
        out = self.fn(head)
        self._out.append(out)
        self.available += len(out)

    def take(self, n: int) -> np.ndarray:
        parts, need = [], n
        while need:
            head = self._out[0]
            if len(head) <= need:
                parts.append(self._out.popleft())
                need -= len(head)
            else:
                parts.append(head[:need])
                self._out[0] = head[need:]
                need = 0
        self.available -= n
        if not parts:
            return self.fn(np.zeros((0,) + self._pending[0].shape[1:], np.float32)) if self._pending else np.zeros(0)
        return np.concatenate(parts) if len(parts) > 1 else parts[0]


def _with_agent_rows(chunks: Iterator[list[Trajectory]], fn) -> Iterator[tuple[list[Trajectory], np.ndarray]]:
    """Each chunk with ``fn`` of its observations (o_0..o_T of each episode, concatenated), the agent
    called on the in-memory batch boundaries."""
    calls = _GridCalls(fn)
    waiting: deque[tuple[list[Trajectory], int]] = deque()
    for chunk in chunks:
        obs = np.concatenate([t.observations for t in chunk]).astype(np.float32, copy=False)
        calls.feed(obs)
        waiting.append((chunk, len(obs)))
        while waiting and calls.available >= waiting[0][1]:
            done, n = waiting.popleft()
            yield done, calls.take(n)
    calls.flush()
    while waiting:
        done, n = waiting.popleft()
        yield done, calls.take(n)


class _ValueFile:
    """V of every observation in file order, on disk (8 bytes a row), read back chunk by chunk."""

    def __init__(self) -> None:
        self._file = tempfile.TemporaryFile()  # noqa: SIM115  (closed by close(), after the last pass)

    def append(self, v: np.ndarray) -> None:
        self._file.write(np.ascontiguousarray(v, np.float64).tobytes())

    def rows(self) -> Callable[[int], np.ndarray]:
        self._file.flush()
        self._file.seek(0)

        def read(n: int) -> np.ndarray:
            return np.frombuffer(self._file.read(8 * n), np.float64)

        return read

    def close(self) -> None:
        self._file.close()


# -- exact percentiles in two passes -------------------------------------------------------------
def _sortable(obs: np.ndarray) -> np.ndarray:
    """float32 values as uint32 keys in the same order (negative values: bits flipped)."""
    u = np.ascontiguousarray(obs, np.float32).view(np.uint32)
    return np.where(u >> 31 == 1, ~u, u | np.uint32(0x80000000))


def _unsortable(key: np.ndarray) -> np.ndarray:
    key = np.asarray(key, np.uint32)
    u = np.where(key >> 31 == 1, key & np.uint32(0x7FFFFFFF), ~key)
    return u.astype(np.uint32).view(np.float32)


class _ExactPercentiles:
    """``np.percentile(obs, p, axis=0)`` of all observations fed, over two passes of the rows."""

    def __init__(self, d: int, percentiles: Sequence) -> None:
        self.d, self.percentiles = d, list(percentiles)
        self.n = 0
        self._high = np.zeros((d, 1 << 16), np.int64)

    def feed_high(self, obs: np.ndarray) -> None:
        keys = _sortable(obs)
        self.n += len(obs)
        for j in range(self.d):
            self._high[j] += np.bincount(keys[:, j] >> 16, minlength=1 << 16)

    def _plan(self) -> None:
        """The ranks each percentile interpolates between, as numpy's linear method picks them."""
        self._terms = []
        ranks = set()
        for p in self.percentiles:
            q = np.true_divide(p, 100)
            virtual = (self.n - 1) * q
            prev = np.floor(virtual)
            nxt = prev + 1
            if virtual >= self.n - 1:
                prev = nxt = -1
            if virtual < 0:
                prev = nxt = 0
            gamma = np.asanyarray(virtual - prev)
            gamma = float(gamma) if type(p) in (int, float) else gamma  # numpy's weak promotion of a Python q
            i, k = (int(prev) % self.n, int(nxt) % self.n)
            self._terms.append((i, k, gamma))
            ranks.update((i, k))
        cum = np.cumsum(self._high, axis=1)
        # per dimension, per rank: its high-16 bucket and its rank within the bucket
        self._where = {}
        for r in sorted(ranks):
            bucket = np.array([np.searchsorted(cum[j], r, side="right") for j in range(self.d)])
            before = np.array([cum[j][b - 1] if b else 0 for j, b in enumerate(bucket)])
            self._where[r] = (bucket, r - before)
        self._low = {r: np.zeros((self.d, 1 << 16), np.int64) for r in self._where}
        self._high = None

    def feed_low(self, obs: np.ndarray) -> None:
        if self._high is not None:
            self._plan()
        keys = _sortable(obs)
        for r, (bucket, _) in self._where.items():
            for j in range(self.d):
                sel = keys[:, j][(keys[:, j] >> 16) == bucket[j]]
                if len(sel):
                    self._low[r][j] += np.bincount(sel & 0xFFFF, minlength=1 << 16)

    def values(self) -> list[np.ndarray]:
        """One (d,) array per percentile, the dtype and bits of ``np.percentile`` on the float32 rows."""
        if self._high is not None:
            self._plan()
        stat = {}
        for r, (bucket, within) in self._where.items():
            keys = [(int(bucket[j]) << 16) | int(np.searchsorted(np.cumsum(self._low[r][j]), within[j], side="right"))
                    for j in range(self.d)]
            stat[r] = _unsortable(np.array(keys, np.uint32))
        out = []
        for i, k, gamma in self._terms:
            a, b = stat[i], stat[k]
            diff = b - a  # numpy's _lerp, step for step
            result = np.add(a, diff * gamma)
            np.subtract(b, diff * (1 - gamma), out=result, where=np.asarray(gamma) >= 0.5, casting="unsafe",
                        dtype=type(result.dtype))
            out.append(result)
        return out


# -- the passes ----------------------------------------------------------------------------------
def stream_scores(agent, path: str | os.PathLike, metrics: Sequence = ("v_goal",),
                  q_estimator: str | QEstimator = "tabular", q_params: Mapping | None = None,
                  aggregate: str = "mean", chunk_episodes: int = DEFAULT_CHUNK_EPISODES,
                  progress: ProgressFn | None = None,
                  on_score: Callable[[TrajectoryScore], None] | None = None) -> dict[str, StreamedScores]:
    """Every metric of ``metrics`` over the dataset file at ``path``, by label, read in chunks.

    ``on_score`` (optional) receives each trajectory's full :class:`TrajectoryScore` (per-step
    arrays) as its chunk is scored, to export or check steps without keeping them.
    """
    stream = DatasetStream(path, chunk_episodes=chunk_episodes)
    agent_env = getattr(getattr(agent, "spec", None), "id", None)
    if agent_env != stream.env_id:
        raise SpaceMismatchError(f"the agent is for {agent_env} but the dataset holds episodes of {stream.env_id};"
                                 " pass an agent and a dataset of the same env")
    specs = [MetricSpec.parse(m) for m in metrics]
    estimator = q_estimator if isinstance(q_estimator, QEstimator) else make_q_estimator(q_estimator, q_params)
    if isinstance(q_estimator, QEstimator) and q_params:
        raise InvalidParameterError("give q_params to make_q_estimator, not with an estimator instance")
    if estimator.name == "native":
        raise InvalidParameterError("the native Q-estimator is not streamed (the DQN is asked about a whole"
                                    " dataset at once); load the dataset whole, or use tabular or lookahead")
    if estimator.name == "rollout" and getattr(estimator, "source", None) is None:
        raise InvalidParameterError("the rollout Q-estimator needs the dataset loaded whole (it names the policy that"
                                    " played each episode); drop --stream, or use --q-estimator tabular or lookahead")
    spec = get_env_spec(stream.env_id)
    tabular = isinstance(estimator, TabularQ)
    need_percentiles = tabular and estimator.obs_range is None
    passes = 2 + (int(need_percentiles) + 1 if tabular else 0)
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], passes * stream.num_episodes)

    values = _ValueFile()
    try:
        # 1. summary
        hasher = content_hasher(stream.env_id)
        facts = {k: [] for k in ("episode_id", "return", "length", "success", "collected", "v_final", "trend")}
        v_min, v_max = np.inf, -np.inf
        pct = None
        n_obs = 0
        for chunk, v in _with_agent_rows(stream.chunks(), lambda o: np.asarray(agent.values(o), np.float64).reshape(-1)):
            check_finite(v, "V(o)")
            values.append(v)
            if len(v):
                v_min, v_max = min(v_min, float(v.min())), max(v_max, float(v.max()))
            start = 0
            for t in chunk:
                hash_trajectory(hasher, t)
                start += len(t.observations)
                facts["episode_id"].append(t.episode_id)
                facts["return"].append(t.episode_return)
                facts["length"].append(t.length)
                facts["success"].append(spec.is_success(t.episode_return, t.terminated))
                facts["collected"].append(t.collected_at_timestep)
                facts["v_final"].append(abs(v[start - 1]))
                if facts["success"][-1]:
                    facts["trend"].append(B.episode_value_trend(v[start - len(t.observations):start], t.terminated))
                tick()
            n_obs += len(v)
            if need_percentiles:
                obs = np.concatenate([t.observations for t in chunk]).astype(np.float32, copy=False)
                if pct is None:
                    pct = _ExactPercentiles(obs.shape[1], [estimator.params["percentile_low"],
                                                           estimator.params["percentile_high"]])
                pct.feed_high(obs)
        dataset_key = hasher.hexdigest()[:16]
        v_range = (v_min, v_max) if n_obs else (0.0, 0.0)
        success = np.array(facts["success"], bool)
        v_final_abs = np.array(facts["v_final"], np.float64)
        v_final = v_final_summary(v_final_abs, success)
        if tabular:  # bind the agent and gamma; the table is filled from the passes below
            QEstimator.fit(estimator, agent)
            _fit_tabular(estimator, stream, values, pct, dataset_key, tick)
        else:
            estimator.fit(agent)
        # 4. scoring
        found = {s.label: [] for s in specs}
        dq_zero = {s.label: [0, 0] for s in specs}  # steps with dQ = 0, steps
        read_v = values.rows()
        probs_fn = lambda o: np.asarray(agent.action_probs(o), np.float64)
        for chunk, probs in _with_agent_rows(stream.chunks(), probs_fn):
            check_finite(probs, "pi(.|o)")
            v = read_v(len(probs))
            offsets = np.concatenate([[0], np.cumsum([len(t.observations) for t in chunk])])
            if estimator.obs_only:
                mask = np.ones(len(v), bool)
                mask[offsets[1:] - 1] = False
                rows = np.flatnonzero(mask)
                obs = np.concatenate([t.observations for t in chunk]).astype(np.float32, copy=False)
                q_all = estimator.q_observations(obs[rows], v[rows])
            q_start = 0
            for i, t in enumerate(chunk):
                r = slice(int(offsets[i]), int(offsets[i + 1]))
                if estimator.obs_only:
                    q = q_all[q_start:q_start + t.length]
                    q_start += t.length
                else:
                    q = estimator.q_trajectory(t, v[r])
                inputs = assemble_inputs(spec, t, q, v[r], probs[r][:-1], estimator.gamma, v_range,
                                         v_final["success_median"])
                for s in specs:
                    m, dq, radical, importance, i_tau = score_inputs(inputs, s, None, aggregate)
                    found[s.label].append(i_tau)
                    dq_zero[s.label][0] += int(np.count_nonzero(dq == 0))
                    dq_zero[s.label][1] += len(dq)
                    if on_score is not None:
                        on_score(TrajectoryScore(
                            episode_id=t.episode_id, metric=m, aggregate=aggregate, inputs=inputs, delta_q=dq,
                            radical=radical, importance=importance, trajectory_importance=i_tau,
                            episode_return=t.episode_return, length=t.length,
                            success=spec.is_success(t.episode_return, t.terminated),
                            collected_at_timestep=t.collected_at_timestep))
                tick()
    finally:
        values.close()
    record = {
        "env_id": spec.id,
        "agent_sha256": getattr(agent, "sha256", None),
        "dataset": dataset_key,
        "dataset_path": str(stream.path),
        "q_estimator": estimator.record(),
        "v_range": list(v_range),
        "v_final": v_final,
        "action_grid": spec.action_grid.tolist() if spec.action_grid is not None else None,
    }
    diagnostics = {"v_final": B.v_final_summary(v_final_abs, success), "v_final_reference": v_final,
                   "value_along_successes": B.summarize_value_trend(facts["trend"])}
    arrays = {"episode_ids": np.array(facts["episode_id"], np.int64), "returns": np.array(facts["return"], np.float64),
              "lengths": np.array(facts["length"], np.int64), "success": success,
              "collected_at_timestep": np.array(facts["collected"], np.int64), "v_final": v_final_abs}
    return {s.label: StreamedScores(env_id=spec.id, metric=s, aggregate=aggregate,
                                    importance=np.array(found[s.label], np.float64), record=record,
                                    diagnostics=diagnostics, dq_zero_steps=dq_zero[s.label][0],
                                    steps=dq_zero[s.label][1], **arrays)
            for s in specs}


def _fit_tabular(estimator: TabularQ, stream: DatasetStream, values: _ValueFile, pct, dataset_key: str, tick) -> None:
    """Passes 2 and 3: the bins' range (exact percentiles), then the Q-table in dataset order."""
    d = None
    if pct is not None:
        for chunk in stream.chunks():
            pct.feed_low(np.concatenate([t.observations for t in chunk]).astype(np.float32, copy=False))
            for _ in chunk:
                tick()
        low, high = pct.values()
        d = len(low)
    else:
        low = high = None
    K = estimator.spec.n_actions
    cells = np.zeros(0, np.int64)
    sums = np.zeros((0, K))
    counts = np.zeros((0, K), np.int64)
    transitions = 0
    read_v = values.rows()
    for chunk in stream.chunks():
        if d is None:
            d = chunk[0].observations.shape[1]
        if estimator.low is None:
            estimator.set_range(low, high, d)
        n_rows = sum(len(t.observations) for t in chunk)
        v = read_v(n_rows)
        obs = np.concatenate([t.observations for t in chunk]).astype(np.float32, copy=False)
        ends = np.cumsum([len(t.observations) for t in chunk]) - 1
        mask = np.ones(n_rows, bool)
        mask[ends] = False
        rows = np.flatnonzero(mask)
        actions, target = td_targets(estimator.spec, chunk, v, rows, estimator.gamma)
        ids = estimator.cell_ids(obs[rows])
        new = np.setdiff1d(ids, cells)
        if len(new):
            at = np.searchsorted(cells, new)
            cells = np.insert(cells, at, new)
            sums = np.insert(sums, at, 0.0, axis=0)
            counts = np.insert(counts, at, 0, axis=0)
        pos = np.searchsorted(cells, ids)
        # One addition at a time in dataset order, as np.bincount adds the in-memory targets.
        np.add.at(sums, (pos, actions), target)
        np.add.at(counts, (pos, actions), 1)
        transitions += len(rows)
        for _ in chunk:
            tick()
    if transitions == 0:
        raise InvalidParameterError("the tabular Q-estimator needs a dataset with at least one transition")
    estimator.fit_table(cells, sums, counts, {"dataset": dataset_key, "dataset_path": str(stream.path),
                                              "transitions": int(transitions)})
