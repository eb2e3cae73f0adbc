"""One recorded episode, as a frozen dataclass whose repr prints shapes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xrl_core.foundations.errors import NotReplayableError

FROZEN_POLICY = -1  # collected_at_timestep of an episode played by the final, frozen agent


@dataclass(frozen=True, eq=False)
class Trajectory:
    """An episode: ``observations`` o_0..o_T (T+1 rows), ``actions`` a_0..a_{T-1}, ``rewards`` r_0..r_{T-1}.

    ``collected_at_timestep`` is the training timestep at which the episode began, or
    ``FROZEN_POLICY`` (-1) for an episode of the final agent.
    """

    episode_id: int
    seed: int | None  # None: not recorded (an imported episode); it can be ranked but not replayed
    observations: np.ndarray = field(repr=False)
    actions: np.ndarray = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    terminated: bool
    truncated: bool
    collected_at_timestep: int = FROZEN_POLICY
    policy: str = "unknown"  # "stochastic" (sampled actions, e.g. training rollouts) or "deterministic"
    # The training checkpoints that played it: checkpoint_ids[i] chose the actions from step
    # checkpoint_starts[i] on (the weights change between rollouts, so a long episode may span two).
    checkpoint_ids: tuple[int, ...] = ()
    checkpoint_starts: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        T = len(self.actions)
        if self.observations.shape[0] != T + 1:
            raise ValueError(
                f"episode {self.episode_id}: {self.observations.shape[0]} observations for {T} actions"
                " (expected T+1)"
            )
        if self.rewards.shape != (T,):
            raise ValueError(f"episode {self.episode_id}: rewards shape {self.rewards.shape}, expected ({T},)")
        ids, starts = tuple(self.checkpoint_ids), tuple(self.checkpoint_starts)
        if len(ids) != len(starts) or (starts and (starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:]))
                                                   or starts[-1] >= max(T, 1))):
            raise ValueError(f"episode {self.episode_id}: checkpoint starts {starts} do not fit {len(ids)} checkpoints"
                             f" over {T} steps")

    @property
    def replayable(self) -> bool:
        """Whether the episode's reset seed is known, so that replay can rebuild its exact states."""
        return self.seed is not None

    def require_seed(self, purpose: str) -> int:
        """The reset seed, or :class:`NotReplayableError` naming what needed it."""
        if self.seed is None:
            raise NotReplayableError(
                f"episode {self.episode_id} has no recorded reset seed (it was imported without one), so {purpose}"
                " cannot rebuild its states; it still ranks (the tabular and native Q-estimators replay nothing): pick an"
                " episode that has its seed, or record episodes with seeds (`xrl collect`, or a Minari dataset whose"
                " episodes carry theirs)")
        return int(self.seed)

    def checkpoint_at(self, t: int) -> int | None:
        """The checkpoint that chose action a_t, or None when the episode names none."""
        if not self.checkpoint_ids:
            return None
        i = int(np.searchsorted(np.asarray(self.checkpoint_starts), int(t), side="right")) - 1
        return int(self.checkpoint_ids[max(i, 0)])

    @property
    def length(self) -> int:
        return int(len(self.actions))

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))

    @property
    def source(self) -> str:
        if self.collected_at_timestep == FROZEN_POLICY:
            return "the final agent"
        return f"training step {self.collected_at_timestep}"

    def __repr__(self) -> str:
        return (
            f"Trajectory(episode_id={self.episode_id}, seed={self.seed if self.replayable else 'unknown'}, length={self.length}, "
            f"return={self.episode_return:.2f}, terminated={self.terminated}, truncated={self.truncated}, "
            f"observations={self.observations.shape}, actions={self.actions.shape}, source={self.source!r},"
            f" policy={self.policy!r})"
        )


def trajectory_key(traj: Trajectory) -> dict:
    """Every recorded column of ``traj`` that a result can depend on, for cache keys."""
    return {"seed": None if traj.seed is None else int(traj.seed), "episode_id": int(traj.episode_id),
            "actions": np.ascontiguousarray(traj.actions), "observations": np.ascontiguousarray(traj.observations),
            "rewards": np.ascontiguousarray(traj.rewards, dtype=np.float64),
            "terminated": bool(traj.terminated), "truncated": bool(traj.truncated),
            "collected_at_timestep": int(traj.collected_at_timestep), "policy": str(traj.policy),
            "checkpoint_ids": [int(i) for i in getattr(traj, "checkpoint_ids", ())],
            "checkpoint_starts": [int(i) for i in getattr(traj, "checkpoint_starts", ())]}
