"""What a renderer needs to know about a path: the seed and every action from step 0.

An original episode and a counterfactual branch look the same here: a branch from step t is the
original's ``actions[:t]`` followed by the forced action(s) and the policy's actions, so replaying
its actions from the seed reproduces it exactly, frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import StepOutOfRangeError

ORIGINAL_LABEL = "original"


@dataclass(frozen=True, eq=False)
class RenderPath:
    """One path to render: ``actions`` a_0..a_{T-1} from ``env.reset(seed=seed)``, rewards r_0..r_{T-1}.

    ``branch_step`` is the step at which it leaves the original (None for the original itself).
    """

    label: str
    seed: int
    actions: np.ndarray = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    terminated: bool
    truncated: bool
    branch_step: int | None = None

    def __post_init__(self) -> None:
        # Normalized once so cache keys do not depend on whether a caller passed lists or arrays.
        actions = np.asarray(self.actions)
        if actions.dtype.kind in "iub":
            actions = actions.astype(np.int64)
        else:
            actions = actions.astype(np.float32)
        rewards = np.asarray(self.rewards, dtype=np.float64).reshape(-1)
        if rewards.shape[0] != actions.shape[0]:
            raise ValueError(f"path {self.label!r}: {rewards.shape[0]} rewards for {actions.shape[0]} actions")
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "rewards", rewards)
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "terminated", bool(self.terminated))
        object.__setattr__(self, "truncated", bool(self.truncated))

    @classmethod
    def from_trajectory(cls, traj, label: str = ORIGINAL_LABEL) -> "RenderPath":
        return cls(label, traj.require_seed("rendering"), traj.actions, traj.rewards, traj.terminated, traj.truncated)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))

    def cumulative_return(self, t: int) -> float:
        """The return collected before step t, i.e. r_0 + ... + r_{t-1}."""
        return float(np.sum(self.rewards[: max(0, min(int(t), self.length))], dtype=np.float64))

    def outcome(self, env_id: str) -> str:
        """How the path ended, in the env's words; "unfinished" for a path cut before its end."""
        if not (self.terminated or self.truncated):
            return "unfinished"
        last = float(self.rewards[-1]) if self.length else 0.0
        return get_env_spec(env_id).outcome(self.terminated, self.truncated, last)

    def check_step(self, t, allow_final: bool = True) -> int:
        last = self.length if allow_final else self.length - 1
        if not isinstance(t, (int, np.integer)) or isinstance(t, bool) or t < 0 or t > last:
            raise StepOutOfRangeError(
                f"step {t} is outside path {self.label!r}, which has steps 0..{last} (length {self.length})"
            )
        return int(t)

    def fingerprint(self) -> dict:
        """Everything the rendered pixels depend on, for cache keys."""
        return {
            "label": self.label,
            "seed": self.seed,
            "actions": self.actions,
            "rewards": self.rewards,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "branch_step": self.branch_step,
        }

    def __repr__(self) -> str:
        return (
            f"RenderPath(label={self.label!r}, seed={self.seed}, length={self.length}, "
            f"return={self.episode_return:.2f}, terminated={self.terminated}, truncated={self.truncated}, "
            f"branch_step={self.branch_step}, actions={self.actions.shape})"
        )


def as_render_path(obj, label: str | None = None) -> RenderPath:
    """A :class:`RenderPath` from a RenderPath, a Trajectory or any object with the same fields.

    Counterfactual branches qualify as long as they carry the whole action sequence from step 0.
    """
    if isinstance(obj, RenderPath):
        if label is None or label == obj.label:
            return obj
        return RenderPath(label, obj.seed, obj.actions, obj.rewards, obj.terminated, obj.truncated, obj.branch_step)
    missing = [name for name in ("seed", "actions", "rewards", "terminated", "truncated") if not hasattr(obj, name)]
    if missing:
        raise TypeError(f"cannot render a {type(obj).__name__}: it has no {', '.join(missing)}")
    if hasattr(obj, "require_seed"):  # a Trajectory: an imported one may have no seed to replay from
        obj.require_seed("rendering")
    name = label if label is not None else getattr(obj, "label", None) or ORIGINAL_LABEL
    branch_step = getattr(obj, "branch_step", None)
    return RenderPath(name, obj.seed, obj.actions, obj.rewards, obj.terminated, obj.truncated,
                      None if branch_step is None else int(branch_step))


def action_label(env_id: str, action) -> str:
    """The name of a recorded action, e.g. "fire left engine" (continuous: see ``EnvSpec.taken_action_name``)."""
    return get_env_spec(env_id).taken_action_name(action)


NULL_LABEL = "same action, policy plays on"


def counterfactual_paths(result, traj, step: int) -> list[RenderPath]:
    """The original, its null branch and its branches from ``step`` out of a counterfactual result, ready to render.

    ``result`` is a :class:`xrl_core.counterfactuals.records.CounterfactualResult` (read by its fields only,
    so this module does not import the agent stack); the original is labelled with the action the agent
    took there, the null branch (that action again, then the same policy playing on: the yardstick the
    verdicts compare with) as such, each branch with its forced action, so the panels read as the choice
    they are. With sampled continuations one panel per choice shows its first continuation, labelled
    "1 of N": the verdicts rest on all N, the video would not fit them.
    """
    original = RenderPath.from_trajectory(
        traj, label=f"{ORIGINAL_LABEL}: {action_label(result.env_id, traj.actions[int(step)])}")
    branches = [b for b in result.branches if b.step == int(step)]
    nulls = [b for b in getattr(result, "nulls", ()) if b.step == int(step)]
    samples = len({b.sample for b in branches})
    shown = min({b.sample for b in branches}, default=0)
    of = f" (1 of {samples})" if samples > 1 else ""
    paths = [original]
    for b in nulls[:1]:
        paths.append(RenderPath(NULL_LABEL + of, result.seed, b.actions, b.rewards, b.terminated, b.truncated, int(b.step)))
    for b in branches:
        if b.sample == shown:
            paths.append(RenderPath(b.action_name + of, result.seed, b.actions, b.rewards, b.terminated, b.truncated,
                                    int(b.step)))
    return paths
