"""What a dataset's values must satisfy for its env (finite, inside the spaces), probed once per env."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xrl_core.errors import DatasetError


@dataclass(frozen=True)
class SpaceFacts:
    """What a dataset's values are checked against: the env's spaces."""

    obs_dim: int
    obs_limit: np.ndarray  # per dimension: a recorded |o| beyond this is no observation of the env
    action_dim: int
    action_low: np.ndarray | None  # continuous actions only
    action_high: np.ndarray | None


# Observations may leave the declared box a little (LunarLander's x when it flies off), never by
# orders of magnitude; unbounded dimensions get a fixed ceiling.
OBS_LIMIT_FACTOR = 100.0


OBS_LIMIT_UNBOUNDED = 1e6


_SPACES: dict[str, SpaceFacts] = {}


def env_space_facts(env_id: str) -> SpaceFacts:
    if env_id not in _SPACES:
        import gymnasium as gym

        from xrl_core.envs import make_env

        env = make_env(env_id)
        try:
            obs, act = env.observation_space, env.action_space
            bound = np.maximum(np.abs(np.asarray(obs.low, np.float64)), np.abs(np.asarray(obs.high, np.float64))).reshape(-1)
            limit = np.where(np.isfinite(bound), np.maximum(bound, 1.0) * OBS_LIMIT_FACTOR, OBS_LIMIT_UNBOUNDED)
            if isinstance(act, gym.spaces.Box):
                facts = SpaceFacts(int(np.prod(obs.shape)), limit, int(np.prod(act.shape)),
                                   np.asarray(act.low, np.float32).reshape(-1), np.asarray(act.high, np.float32).reshape(-1))
            else:
                facts = SpaceFacts(int(np.prod(obs.shape)), limit, 1, None, None)
        finally:
            env.close()
        _SPACES[env_id] = facts
    return _SPACES[env_id]


def get_env_obs_dim(env_id: str) -> int:
    return env_space_facts(env_id).obs_dim


def _first_bad(bad_rows: np.ndarray, offsets: np.ndarray, episode_ids) -> tuple[int, int]:
    """(episode id, step) of the first True row of ``bad_rows`` (rows of all episodes, concatenated)."""
    row = int(np.flatnonzero(bad_rows)[0])
    i = int(np.searchsorted(offsets, row, side="right") - 1)
    return int(episode_ids[i]), row - int(offsets[i])


def check_values(path, env_id, spec, obs, obs_offsets, actions, act_offsets, rewards, rew_offsets, cols) -> None:
    """Refuse values no episode of ``env_id`` can hold: non-finite numbers, observations far outside
    the observation space, continuous actions outside the action space, negative seeds, empty episodes."""
    ids = cols["episode_id"]
    facts = env_space_facts(env_id)
    bad = ~np.isfinite(obs).all(axis=1)
    if bad.any():
        ep, t = _first_bad(bad, obs_offsets, ids)
        raise DatasetError(f"{path}: episode {ep} has a non-finite observation (NaN or inf) at step {t};"
                           " the file is corrupt or was edited")
    bad = (np.abs(obs) > facts.obs_limit).any(axis=1)
    if bad.any():
        ep, t = _first_bad(bad, obs_offsets, ids)
        raise DatasetError(f"{path}: episode {ep}'s observation at step {t} lies far outside {env_id}'s observation"
                           f" space (|o| > {OBS_LIMIT_FACTOR:g} x its bounds); the file is corrupt or was edited")
    bad = ~np.isfinite(rewards)
    if bad.any():
        ep, t = _first_bad(bad, rew_offsets, ids)
        raise DatasetError(f"{path}: episode {ep} has a non-finite reward (NaN or inf) at step {t};"
                           " the file is corrupt or was edited")
    if not np.all(np.isfinite(np.asarray(cols["return"], np.float64))):
        raise DatasetError(f"{path}: some episode's return is not finite; the file is corrupt or was edited")
    if spec.is_continuous and len(actions):
        bad = ~np.isfinite(actions).all(axis=1)
        if bad.any():
            ep, t = _first_bad(bad, act_offsets, ids)
            raise DatasetError(f"{path}: episode {ep} has a non-finite action (NaN or inf) at step {t}")
        tol = 1e-6
        bad = ((actions < facts.action_low - tol) | (actions > facts.action_high + tol)).any(axis=1)
        if bad.any():
            ep, t = _first_bad(bad, act_offsets, ids)
            raise DatasetError(f"{path}: episode {ep}'s action at step {t} is outside {env_id}'s action space"
                               f" [{facts.action_low.min():g}, {facts.action_high.max():g}]; the file is corrupt or"
                               " was edited")
    # An unknown seed (None) is allowed: the episode ranks but is not replayable.
    negative = [i for i, seed in enumerate(cols["seed"]) if seed is not None and int(seed) < 0]
    if negative:
        raise DatasetError(f"{path}: episode {int(ids[negative[0]])} has a negative seed;"
                           " env.reset takes seeds of 0 or more")
    lengths = np.asarray(cols["length"], np.int64)
    if (lengths < 1).any():
        raise DatasetError(f"{path}: episode {int(ids[int(np.flatnonzero(lengths < 1)[0])])} has no steps;"
                           " every episode takes at least one action")
