"""What an engine is given and gives back: a branch's spec, and the rollout it played."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RAW_FORCED = 2 ** 31  # BranchSpec.first_forced of a raw forced action (noise seeds are non-negative)


@dataclass(frozen=True)
class BranchSpec:
    """Restore step ``step``; force ``forced`` ((absolute step, action index) pairs, sorted); then the policy.

    A forced action is an action (or grid) index, or, for continuous actions, a raw env action as a tuple
    of floats (:meth:`hold_raw`: the recorded action of a null branch, played bit for bit, not its grid point).

    ``stop``: the absolute step at which the branch stops (it plays steps ``step .. stop - 1``, ending
    neither terminated nor truncated unless the env ended it there); None: to the episode's end. A
    stopped branch is the first ``stop - step`` steps of the same branch played on (same noise seed)."""

    step: int
    forced: tuple[tuple[int, int], ...] = ()
    sample: int = 0  # index of the stochastic sample (its noise seed); 0 when deterministic
    stop: int | None = None

    def __post_init__(self) -> None:
        steps = [s for s, _ in self.forced]
        if steps != sorted(set(steps)) or (steps and steps[0] < self.step):
            raise ValueError(f"forced steps {steps} must be distinct, sorted and at or after step {self.step}")
        if self.stop is not None and (self.stop <= self.step or (steps and steps[-1] >= self.stop)):
            raise ValueError(f"stop {self.stop} must come after step {self.step} and every forced step {steps}")

    @classmethod
    def hold(cls, step: int, action_index: int, hold: int = 1, sample: int = 0, stop: int | None = None) -> BranchSpec:
        """Force ``action_index`` for ``hold`` steps from ``step`` (a counterfactual branch)."""
        return cls(step, tuple((step + i, int(action_index)) for i in range(hold)), sample, stop)

    @classmethod
    def hold_raw(cls, step: int, action, hold: int = 1, sample: int = 0, stop: int | None = None) -> BranchSpec:
        """Force the raw continuous env action ``action`` for ``hold`` steps from ``step``."""
        raw = tuple(float(x) for x in np.asarray(action, dtype=np.float32).ravel())
        return cls(step, tuple((step + i, raw) for i in range(hold)), sample, stop)

    @property
    def stop_at(self) -> float:
        """``stop``, or infinity for a branch played to the episode's end."""
        return float("inf") if self.stop is None else self.stop

    @property
    def first_forced(self) -> int:
        """The first forced index (its noise seed's part), :data:`RAW_FORCED` for a raw action, -1 for none."""
        if not self.forced:
            return -1
        k = self.forced[0][1]
        return RAW_FORCED if isinstance(k, tuple) else k


def noise_seed(seed: int, spec: BranchSpec) -> list[int]:
    """A sampled branch's own generator seed: it does not depend on batching, engine or worker count."""
    return [int(seed), spec.step, spec.first_forced, spec.sample]


def forced_env_action(spec_env, k):
    """The env action of a forced entry: an index's action, or a raw action (a tuple) as float32."""
    return np.asarray(k, dtype=np.float32) if isinstance(k, tuple) else spec_env.env_action(k)


@dataclass
class BranchRollout:
    """What a branch did from its ``spec.step`` on."""

    spec: BranchSpec
    actions: np.ndarray = field(repr=False)  # env actions from spec.step on
    rewards: np.ndarray = field(repr=False)
    observations: np.ndarray = field(repr=False)  # o_{step+1} .. o_end
    terminated: bool
    truncated: bool

    @classmethod
    def of(cls, spec: BranchSpec, acts: list, rews: list, obs: list, terminated: bool, truncated: bool) -> BranchRollout:
        """From the lists a stepping loop filled."""
        return cls(spec, np.asarray(acts), np.asarray(rews, dtype=np.float64), np.asarray(obs, dtype=np.float32),
                   bool(terminated), bool(truncated))

    @property
    def length(self) -> int:
        return int(len(self.actions))

    @property
    def stopped(self) -> bool:
        """Cut at ``spec.stop`` with the episode still going (neither terminated nor truncated)."""
        return not (self.terminated or self.truncated)
