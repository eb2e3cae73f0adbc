"""The counterfactual Q-estimator ``rollout``: what each action would have led to, under the policy that acted.

``Q(s_t, k)`` is the discounted return from step t when action (or grid) index k is forced at the
exact state of step t (for ``hold`` steps) and the policy that acted plays on::

    Q(s_t, k) = sum_{i < L} gamma^i r_{t+i}  +  gamma^L V(o_{t+L})   (the last term not after termination)

where the branch plays L steps: to the episode's end, or ``horizon`` steps (H) when it is still going
then. A branch that terminates adds nothing after its last reward; one cut by the env's time limit
(counted from the episode's start) or by the horizon bootstraps the critic's V of its last
observation, as the ``lookahead`` and ``tabular`` estimators bootstrap truncated steps. With
``samples`` N > 1 the policy samples its continuations (each with its own seeded noise, as
counterfactual branches are: ``BranchSpec.sample``) and Q is the mean of the N returns; with N = 1
it plays its mode. For the taken action of a deterministic episode played by that mode, Q is the
episode's own discounted return-to-go (a test).

Who plays on is the policy that acted (:mod:`xrl_core.counterfactuals.policies`): by default the training checkpoint
that played the episode where the dataset has checkpoints, else the loaded agent (``policy``). V is
the loaded agent's critic. Every branch of a trajectory is one job of the rollout engine
(:func:`xrl_core.engines.jobs.run_branch_jobs`: T x K x N branches), on any engine with the same numbers;
Q is cached on disk per trajectory by content (agent, acting weights, trajectory, parameters).

Cost: about T x K x N x min(H, steps left) env steps a trajectory (:func:`rollout_cost`); the
default horizon (:data:`DEFAULT_HORIZON`) keeps one 1000-step LunarLander episode to seconds
(benchmarks/bench_rollout_q.py; docs/METRICS.md).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.data.trajectory import Trajectory, trajectory_key
from xrl_core.engines.jobs import BranchJob, run_branch_jobs
from xrl_core.engines.spec import BranchSpec
from xrl_core.foundations.cache import cache_dir, cache_enabled, cached_file, content_key, verified_file
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.params import ParamSpec
from xrl_core.foundations.progress import ProgressFn
from xrl_core.metrics.agent_outputs import AgentOutputs, check_finite, load_npz
from xrl_core.metrics.q_estimators import GAMMA_PARAM, QEstimator, register_q_estimator
from xrl_core.metrics.radical import delta_q

# The default horizon: 50 steps, then gamma^50 V (0.99^50 = 0.61 of V still counts). One
# 1000-step LunarLander-v3 episode, every step and action (4,000 branches), takes seconds
# with it; played to the end it took minutes (docs/METRICS.md, "rollout", measured).
DEFAULT_HORIZON = 50
POLICY_CHOICES = ("auto", "episode", "final")
TO_THE_END = ("none", "end", "inf")

# Branch env steps a second on this kind of machine (2 cores, every step branched, H = 50), for the
# estimates made before anything ran here; a run of over half a second replaces its env's figure with
# what it measured (:data:`MEASURED_RATE`). LunarLander-v3: 24.5k/s and 20.8k/s measured by
# benchmarks/bench_rollout_q.py at load 1.5-4; the others on the low side of what a loaded machine
# gave (Acrobot-v1 7.2k/s, LunarLanderContinuous-v3 4.1k/s at load 9.5): an estimate too long
# asks the user once more, one too short would not.
DEFAULT_RATE = {"LunarLander-v3": 20_000.0, "LunarLanderContinuous-v3": 8_000.0, "Acrobot-v1": 15_000.0}
FALLBACK_RATE = 8_000.0
MEASURED_RATE: dict[str, float] = {}
# Branch steps played in one engine run at most (about: estimated by rollout_cost), so that the
# branches held until their Q is made stay small (about 32 bytes a step for LunarLander's
# observations: some 60 MB), and each run's Q is stored before the next starts.
CHUNK_STEPS = 2_000_000


def discounted_return(rewards: np.ndarray, gamma: float) -> float:
    """``sum_i gamma^i r_i`` of one branch's rewards (the one formula the estimator and its tests use)."""
    r = np.asarray(rewards, np.float64)
    return float(np.dot(gamma ** np.arange(len(r), dtype=np.float64), r))


@register_q_estimator
class RolloutQ(QEstimator):
    """Counterfactual Q: force action k at the exact state of step t, let the policy that acted play on.

    ``Q(s_t, k) = sum_{i<L} gamma^i r_{t+i} + gamma^L V(o_{t+L})``, the last term only where the branch
    did not terminate (cut by the ``horizon`` or the time limit: bootstrapped). ``horizon`` 0 (or
    ``none``) plays every branch to the episode's end. ``samples`` 1 continues with the policy's mode;
    N > 1 averages N sampled continuations (noise seeded by ``seed``, per branch). ``policy``: who
    plays on (``auto``: the training checkpoint that played the episode where the dataset has
    checkpoints, else the loaded agent; ``episode``; ``final``). Every action is played, the taken
    one too (its branch is the null continuation, not the record).
    """

    name = "rollout"
    obs_only = False
    branches = True
    #: The rollout engine (:data:`xrl_core.engines.jobs.ENGINES`); the numbers do not depend on it. ``auto``
    #: takes the tree engine for envs restored by replay (where it can run): every step of an episode
    #: is a branch point and the branches are short, so the inline engine's prefix replay (O(T^2) a
    #: trajectory) is most of its work (22 short LunarLander episodes, H = 1: 35 s inline).
    engine = "auto"
    PARAMS = (
        GAMMA_PARAM,
        ParamSpec("horizon", "int", DEFAULT_HORIZON, min=0, max=100_000,
                  help="steps a branch plays before gamma^H V(s_{t+H}) is added (0 or none: to the episode's end)"),
        ParamSpec("hold", "int", 1, min=1, max=1000, help="steps the forced action is held"),
        ParamSpec("samples", "int", 1, min=1, max=256,
                  help="continuations per action: 1 plays the policy's mode, N > 1 averages N sampled ones"),
        ParamSpec("seed", "int", 0, min=0, max=2**31 - 1, help="noise seed of sampled continuations"),
        ParamSpec("policy", "choice", "auto", choices=POLICY_CHOICES,
                  help="who plays on: auto (the checkpoint that played the episode where the dataset has"
                       " checkpoints, else the loaded agent), episode or final"),
    )

    def __init__(self, params: Mapping | None = None, policy_source=None) -> None:
        params = dict(params or {})
        if isinstance(params.get("horizon"), str) and params["horizon"].strip().lower() in TO_THE_END:
            params["horizon"] = 0
        super().__init__(params)
        if self.params["horizon"] and self.params["hold"] > self.params["horizon"]:
            raise InvalidParameterError(f"Q-estimator 'rollout': hold ({self.params['hold']}) is longer than the"
                                        f" horizon ({self.params['horizon']}); hold at most horizon steps")
        self.source = policy_source  # a resolved xrl_core.counterfactuals.policies.PolicySource; else made at fit
        self.last_run: dict = {}  # what the last q_trajectories played: trajectories, branches, branch steps, seconds

    def fit(self, agent, dataset=None, outputs: AgentOutputs | None = None) -> "RolloutQ":
        super().fit(agent)
        if self.source is None:
            if dataset is None or not hasattr(dataset, "trajectories"):
                raise InvalidParameterError(
                    "the rollout Q-estimator needs the dataset loaded whole (it names the policy that played each"
                    " episode); drop --stream, or use --q-estimator tabular or lookahead")

            choice = self.params["policy"]
            self.source = resolve_policy_source(agent, dataset, None if choice == "auto" else choice)
        self._fitted_on = {"policy": getattr(self.source, "kind", "given")}
        return self

    @property
    def stochastic(self) -> bool:
        return self.params["samples"] > 1

    # -- Q ------------------------------------------------------------------------------------
    def q_trajectory(self, traj: Trajectory, v_t: np.ndarray, progress: ProgressFn | None = None) -> np.ndarray:
        self._require_fit()
        return self.q_trajectories([traj], progress)[0]

    def q_trajectories(self, trajs: Sequence[Trajectory], progress: ProgressFn | None = None) -> list[np.ndarray]:
        """Q (T, K) of each trajectory; those not cached are played together: one engine run per chunk
        of at most about :data:`CHUNK_STEPS` branch steps (what the branches hold in memory), each
        chunk stored as it ends. ``progress(done, total)`` counts branches."""
        self._require_fit()
        out: list[np.ndarray | None] = [None] * len(trajs)
        keys = [self._cache_key(t) for t in trajs]
        missing = []
        for i, (traj, key) in enumerate(zip(trajs, keys)):
            if traj.length == 0:
                out[i] = np.zeros((0, self.spec.n_actions))
            elif (hit := self._cached(key, traj)) is not None:
                out[i] = hit
            else:
                missing.append(i)
        per_step = self.spec.n_actions * self.params["samples"]
        total = sum(trajs[i].length for i in missing) * per_step
        self.last_run = {"trajectories": 0, "branches": 0, "branch_steps": 0, "seconds": 0.0}
        done = 0
        for chunk in self._chunks([trajs[i] for i in missing], missing):
            report = None if progress is None else (lambda d, _n, before=done: progress(before + d, total))
            for i, q in zip(chunk, self._play([trajs[i] for i in chunk], report)):
                out[i] = q
                self._store(keys[i], q)
            done += sum(trajs[i].length for i in chunk) * per_step
        return out  # type: ignore[return-value]

    def _chunks(self, trajs: Sequence[Trajectory], indices: Sequence[int]) -> list[list[int]]:
        """``indices`` cut, in order, into runs of about :data:`CHUNK_STEPS` expected branch steps (at least one each)."""
        chunks: list[list[int]] = []
        load = 0
        for traj, i in zip(trajs, indices):
            steps = _branch_steps(traj.length, self.params["horizon"]) * self.spec.n_actions * self.params["samples"]
            if not chunks or load + steps > CHUNK_STEPS:
                chunks.append([])
                load = 0
            chunks[-1].append(i)
            load += steps
        return chunks

    def specs(self, traj: Trajectory) -> list:
        """Every branch of ``traj``: step t, action k, sample s, in that order (T x K x N)."""
        h, hold, n = self.params["horizon"], self.params["hold"], self.params["samples"]
        return [BranchSpec.hold(t, k, hold, s, t + h if h else None)
                for t in range(traj.length) for k in range(self.spec.n_actions) for s in range(n)]

    def _play(self, trajs: Sequence[Trajectory], progress: ProgressFn | None) -> list[np.ndarray]:
        engine = self.engine
        if engine == "auto" and self.spec.state_route == "replay":
            engine = "tree"  # choose_engine gives the inline one where the tree engine cannot run
        jobs = [BranchJob(t, self.specs(t), self.source.for_trajectory(t), engine) for t in trajs]
        started = time.perf_counter()
        played = run_branch_jobs(self.agent, jobs, stochastic=self.stochastic, seed=self.params["seed"],
                                 progress=progress, executor=self.executor)
        elapsed = time.perf_counter() - started
        steps = sum(r.length for rs in played for r in rs)
        run = self.last_run
        run.update(trajectories=run["trajectories"] + len(trajs), branches=run["branches"] + sum(map(len, played)),
                   branch_steps=run["branch_steps"] + int(steps), seconds=run["seconds"] + elapsed)
        if elapsed > 0.5:  # long enough to be a rate, not start-up
            MEASURED_RATE[self.spec.id] = steps / elapsed
        return [self.q_from_branches(rs, traj.length) for traj, rs in zip(trajs, played)]

    def q_from_branches(self, rollouts: Sequence, steps: int) -> np.ndarray:
        """Q (``steps``, K) from branches in the order of :meth:`specs` (step, action, sample)."""
        T, K, n = int(steps), self.spec.n_actions, self.params["samples"]
        gamma = self.gamma
        g = np.array([discounted_return(r.rewards, gamma) for r in rollouts], np.float64)
        boot = np.array([not r.terminated for r in rollouts], bool)
        if boot.any():
            last = np.array([r.observations[-1] for r, b in zip(rollouts, boot) if b], np.float32)
            v_last = np.asarray(self.agent.values(last), np.float64).reshape(-1)
            lengths = np.array([r.length for r, b in zip(rollouts, boot) if b], np.float64)
            g[boot] += gamma ** lengths * v_last
        q = g.reshape(T, K, n).mean(axis=2)
        check_finite(q, "rollout Q")
        return q

    # -- the cache ------------------------------------------------------------------------------
    def _cache_key(self, traj: Trajectory) -> str | None:
        sha = getattr(self.agent, "sha256", None)
        if not sha or not cache_enabled() or traj.length == 0:
            return None
        policies = self.source.for_trajectory(traj)
        acting = sorted({policies.key(t) for t in range(traj.length)})
        params = {k: v for k, v in self.params.items() if k != "policy"}
        return content_key("rollout-q-v1", sha, self.spec.id, self.spec.action_grid, trajectory_key(traj),
                           self.source.kind, acting, {**params, "gamma": self.gamma})

    def _path(self, key: str) -> Path:
        return cache_dir() / "rollout-q" / f"{key}.npz"

    def _cached(self, key: str | None, traj: Trajectory) -> np.ndarray | None:
        if key is None:
            return None
        path = self._path(key)
        if not (path.exists() and verified_file(path, "rollout-q", key)):
            return None
        loaded = load_npz(path, ("q",))
        if (loaded is None or loaded[0].shape != (traj.length, self.spec.n_actions) or loaded[0].dtype.kind != "f"
                or not np.all(np.isfinite(loaded[0]))):
            return None
        return loaded[0]

    def _store(self, key: str | None, q: np.ndarray) -> None:
        if key is not None:
            cached_file("rollout-q", key, ".npz", lambda tmp: np.savez(tmp, q=q))


# -- what it costs, and the importance it gives ------------------------------------------------
def _branch_steps(T: int, horizon: int) -> int:
    """sum over t < T of min(H, T - t) (H = 0: T - t), the steps one action's branches of a T-step episode play."""
    if not horizon or horizon >= T:
        return T * (T + 1) // 2
    return horizon * (horizon + 1) // 2 + (T - horizon) * horizon


def rollout_cost(spec, lengths: Sequence[int], params: Mapping | None = None) -> dict:
    """The env steps the branches of trajectories of ``lengths`` take, and the seconds expected.

    Per trajectory of T steps: K x N branches a step, each playing min(H, T - t) steps (to the end:
    T - t, the recorded episode's rest; a branch may end sooner or later). Seconds: over the rate this
    process measured on its last run for this env, else :data:`DEFAULT_RATE`."""
    p = RolloutQ(params).params
    per_step = spec.n_actions * p["samples"]  # branches a step
    steps = sum(_branch_steps(int(T), p["horizon"]) for T in lengths) * per_step
    rate = MEASURED_RATE.get(spec.id, DEFAULT_RATE.get(spec.id, FALLBACK_RATE))
    return {"branches": int(sum(lengths)) * per_step, "branch_steps": steps, "steps_per_s": rate,
            "seconds": steps / rate, "measured": spec.id in MEASURED_RATE}


def rollout_plan(agent, dataset, params: Mapping | None = None, policy=None,
                 trajectories: Sequence[Trajectory] | None = None) -> tuple[RolloutQ, list[Trajectory], dict]:
    """What asking for the rollout Q of ``trajectories`` (default: the dataset's) would play: the fitted
    estimator, the trajectories whose Q is not cached yet, and their :func:`rollout_cost`. A front-end
    shows the cost, and plays them (``estimator.q_trajectories(todo, progress)``) once the user agrees."""
    est = RolloutQ(params, policy_source=policy).fit(agent, dataset)
    trajs = list(dataset.trajectories if trajectories is None else trajectories)
    todo = [t for t in trajs if t.length and est._cached(est._cache_key(t), t) is None]
    return est, todo, rollout_cost(est.spec, [t.length for t in todo], est.params)


def rollout_importance(agent, dataset, trajectories: Sequence[Trajectory | int] | None = None,
                       params: Mapping | None = None, policy=None, executor=None,
                       progress: ProgressFn | None = None) -> dict[int, np.ndarray]:
    """ΔQ_t = max_k Q(s_t, k) - min_k Q(s_t, k) of the ``rollout`` estimator, per episode id.

    ``trajectories``: dataset trajectories or episode ids (default: every one); ``params``: the
    estimator's (horizon, hold, samples, seed, gamma, policy); ``policy``: a resolved
    :class:`xrl_core.counterfactuals.policies.PolicySource` (else the ``policy`` parameter resolves one against
    ``dataset``); ``executor``: where the branches run. Every trajectory's branches go to the engine
    at once; cached per trajectory as the estimator caches."""
    est = RolloutQ(params, policy_source=policy)
    if executor is not None:
        est.executor = executor
    est.fit(agent, dataset)
    chosen = list(dataset.trajectories) if trajectories is None else [
        dataset.by_id(int(t)) if isinstance(t, (int, np.integer)) else t for t in trajectories]
    qs = est.q_trajectories(chosen, progress)
    return {int(t.episode_id): np.asarray(delta_q(q), np.float64) for t, q in zip(chosen, qs)}
