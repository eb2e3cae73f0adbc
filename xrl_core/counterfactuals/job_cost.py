"""What a heavy job will cost, said before it starts.

A job's estimate is the work it will do (branches, branch steps) over a rate measured on this kind of
machine (2 cores); work already in the disk cache is left out. Front-ends print it before the job
starts, and above :data:`CONFIRM_ABOVE_S` ask the user (the CLI's ``--yes`` answers in advance,
xrl_core.cli.confirm). The estimates are orders of magnitude, not promises: on a loaded machine a job
takes longer; each rate says where it was measured.

- ``lookahead`` Q: one branch per action not taken at every step not cached (every grid action for a
  continuous env). The fork route costs about :data:`FORK_S` wall a branch on 2 workers
  (docs/METRICS.md: 1000 LunarLander-v3 steps, 3000 forks, in 6.5-10 s; 9000 LunarLanderContinuous-v3
  forks in 33-64 s); the direct state route (Acrobot) about :data:`DIRECT_S` (0.8 s for the 1000
  branches of a 500-step episode); the replay route replays the prefix of every branch.
- ``rollout`` Q: :func:`xrl_core.metrics.rollout_q.rollout_cost` (its branch steps over the rate this
  process measured last, else the env's default).
- counterfactual branches (``explain``): every branch plays from its step to about the recorded
  episode's end, over the same branch-step rate.
- ``tabular`` and ``native`` Q: one batched pass over the dataset, seconds at most: no estimate.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from xrl_core.metrics.q_estimators import make_q_estimator
from xrl_core.metrics.rollout_q import DEFAULT_RATE, FALLBACK_RATE, MEASURED_RATE, rollout_plan

CONFIRM_ABOVE_S = 300.0  # above this, a front-end asks before starting
FORK_S = 0.0035  # seconds of wall time a lookahead branch by the fork route, 2 workers
DIRECT_S = 0.001  # seconds a lookahead branch by a direct state route (Acrobot)
REPLAY_STEPS_PER_S = 20_000.0  # env steps a second replaying a prefix (TESTING.md: raw env steps, one core)
# PPO training steps a second by recipe, from the bundled runs' manifests (docs/ASSETS.md; another
# training beside each): paper (1 env, 10 epochs) 837,632 steps in 1,788 s and 2,000,896 in 3,027 s;
# zoo (16 envs, 4 epochs) 1,015,808 in 453 s.
TRAIN_STEPS_PER_S = {"paper": 600.0, "zoo": 2_200.0}


@dataclass(frozen=True)
class JobEstimate:
    """``what`` will take about ``seconds``, by ``basis``; ``smaller`` says how to ask for less."""

    what: str
    seconds: float
    basis: str = ""
    smaller: str = ""

    @property
    def text(self) -> str:
        basis = f"; {self.basis}" if self.basis else ""
        return f"{self.what}: about {duration(self.seconds)}{basis}"

    def to_dict(self) -> dict:
        return {"what": self.what, "seconds": self.seconds, "basis": self.basis, "smaller": self.smaller}


def duration(seconds: float) -> str:
    """``40 s``, ``12 min``, ``1.5 h``: a duration as a person reads an estimate."""
    s = max(float(seconds), 0.0)
    if s < 90:
        return f"{max(round(s), 1)} s"
    if s < 90 * 60:
        return f"{round(s / 60)} min"
    return f"{s / 3600:.1f} h"


def combine(estimates: Iterable[JobEstimate | None], what: str | None = None) -> JobEstimate | None:
    """One estimate for several jobs run one after another (None where none of them has one)."""
    parts = [e for e in estimates if e is not None]
    if not parts:
        return None
    if len(parts) == 1 and what is None:
        return parts[0]
    seconds = sum(e.seconds for e in parts)
    smaller = next((e.smaller for e in parts if e.smaller), "")
    return JobEstimate(what or "; ".join(e.what for e in parts), seconds, parts[0].basis, smaller)


def _n(count: int, word: str) -> str:
    return f"{count:,} {word if count == 1 else word + ('es' if word.endswith('ch') else 's')}"


# -- Q-estimators ---------------------------------------------------------------------------------
def lookahead_estimate(agent, trajectories: Sequence, params=None) -> JobEstimate | None:
    """The lookahead Q of ``trajectories``: their branches not cached, by the route they would take."""
    est = make_q_estimator("lookahead", params).fit(agent)
    spec = est.spec
    todo = [t for t in trajectories if t.length and t.replayable and not est.is_cached(t)]
    if not todo:
        return None
    per_step = spec.n_actions - (0 if spec.is_continuous else 1)
    steps = sum(int(t.length) for t in todo)
    branches = steps * per_step
    route = est.route()
    if route == "fork":
        seconds, basis = branches * FORK_S, f"about {FORK_S * 1000:.1f} ms a branch by the fork route on 2 workers"
    elif spec.state_route != "replay":
        seconds, basis = branches * DIRECT_S, f"about {DIRECT_S * 1000:.1f} ms a branch, state set directly"
    else:
        replayed = sum(int(t.length) * (int(t.length) + 1) // 2 for t in todo) * per_step
        seconds = branches * DIRECT_S + replayed / REPLAY_STEPS_PER_S
        basis = f"each branch replays its prefix, {REPLAY_STEPS_PER_S:,.0f} env steps a second"
    return JobEstimate(f"the lookahead Q of {_n(len(todo), 'episode')} ({steps:,} steps, {branches:,} one-step"
                       " branches)", seconds, basis,
                       "use --q-estimator tabular to rank a whole dataset, or fewer episodes (--filter)")


def rollout_estimate(agent, dataset, params=None, trajectories: Sequence | None = None, policy=None,
                     what: str = "the rollout Q") -> JobEstimate | None:
    """The rollout (counterfactual) Q of ``trajectories`` (default: the dataset's) not cached yet; ``policy``: a
    resolved :class:`xrl_core.counterfactuals.policies.PolicySource` (else the ``policy`` parameter's)."""
    _, todo, cost = rollout_plan(agent, dataset, params, policy=policy, trajectories=trajectories)
    if not todo:
        return None
    rate = f"{cost['steps_per_s']:,.0f} branch steps a second ({'measured here' if cost['measured'] else 'typical'})"
    return JobEstimate(f"{what} of {_n(len(todo), 'episode')} ({cost['branches']:,} branches,"
                       f" {cost['branch_steps']:,} branch steps)", float(cost["seconds"]), rate,
                       "a shorter horizon (--q-param horizon=H), fewer episodes, or --q-estimator tabular")


def q_estimate(name: str, params, agent, dataset, trajectories: Sequence | None = None) -> JobEstimate | None:
    """The Q-estimator ``name``'s work on ``trajectories`` (default: every episode of ``dataset``); None for the
    estimators that make Q in one batched pass (tabular, native) and for a plugin's, which this cannot know."""
    trajs = list(dataset.trajectories if trajectories is None else trajectories)
    if name == "lookahead":
        return lookahead_estimate(agent, trajs, params)
    if name == "rollout":
        return rollout_estimate(agent, dataset, params, trajs)
    return None


# -- counterfactual branches ------------------------------------------------------------------------
def branches_estimate(spec, traj, branch_steps: Sequence[int], smaller: str = "") -> JobEstimate:
    """Branches of ``traj`` from the steps ``branch_steps`` (one entry a branch), each played to about the
    recorded episode's end."""
    steps = sum(max(int(traj.length) - int(t), 1) for t in branch_steps)
    rate = MEASURED_RATE.get(spec.id, DEFAULT_RATE.get(spec.id, FALLBACK_RATE))
    return JobEstimate(f"{_n(len(branch_steps), 'branch')} of episode {traj.episode_id} (about {steps:,} branch"
                       " steps)", steps / rate, f"{rate:,.0f} branch steps a second (typical)", smaller)


# -- training -------------------------------------------------------------------------------------
def train_estimate(preset: str, timesteps: int) -> JobEstimate:
    """``xrl train``: its timesteps over the recipe's measured rate (:data:`TRAIN_STEPS_PER_S`)."""
    rate = TRAIN_STEPS_PER_S.get(preset, min(TRAIN_STEPS_PER_S.values()))
    return JobEstimate(f"training PPO for {int(timesteps):,} steps ({preset} recipe)", int(timesteps) / rate,
                       f"about {rate:,.0f} steps a second, as the bundled runs trained (docs/ASSETS.md)",
                       "fewer --timesteps")
