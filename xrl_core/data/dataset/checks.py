"""What a dataset's values must satisfy for its env (finite, inside the spaces), probed once per env."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pyarrow as pa

from xrl_core.envs.spec import make_env
from xrl_core.foundations.errors import DatasetError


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


INT64_MAX = 2**63 - 1

# What a value may be, at most, in magnitude: any reward and any episode's return. Far beyond every
# env's (a few hundred per step), and low enough that sums and squares over a million episodes stay
# finite: a file of rewards 1e308 would otherwise rank with "return mean inf".
REWARD_LIMIT = 1e12


_SPACES: dict[str, SpaceFacts] = {}


def env_space_facts(env_id: str) -> SpaceFacts:
    if env_id not in _SPACES:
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
    bad = np.abs(rewards) > REWARD_LIMIT
    if bad.any():
        ep, t = _first_bad(bad, rew_offsets, ids)
        raise DatasetError(f"{path}: episode {ep}'s reward at step {t} is {rewards[np.flatnonzero(bad)[0]]:g}, beyond"
                           f" {REWARD_LIMIT:g} in magnitude (no env's); the file is corrupt or was edited")
    check_episode_scalars(path, env_id, spec, cols)
    # Each reward is bounded, so the running sum is finite; an episode's sum is a difference of two of its entries.
    running = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    offsets = np.asarray(rew_offsets, np.int64)
    sums = running[offsets[1:]] - running[offsets[:-1]]
    bad = ~np.isfinite(sums) | (np.abs(sums) > REWARD_LIMIT)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DatasetError(f"{path}: episode {int(ids[i])}'s rewards sum to {sums[i]:g}, not a finite return within"
                           f" {REWARD_LIMIT:g} in magnitude; the file is corrupt or was edited")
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


def check_episode_scalars(path, env_id, spec, cols) -> None:
    """The checks of :func:`check_values` on the per-episode scalars alone (a read without the steps):
    returns finite and bounded, seeds in 0..2**63-1, lengths within 1..the env's time limit."""
    ids = cols["episode_id"]
    returns = np.asarray(cols["return"], np.float64)
    bad = ~np.isfinite(returns) | (np.abs(returns) > REWARD_LIMIT)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DatasetError(f"{path}: episode {int(ids[i])}'s return is {returns[i]:g}, not a finite number within"
                           f" {REWARD_LIMIT:g} in magnitude; the file is corrupt or was edited")
    # An unknown seed (None) is allowed: the episode ranks but is not replayable.
    negative = [i for i, seed in enumerate(cols["seed"]) if seed is not None and int(seed) < 0]
    if negative:
        raise DatasetError(f"{path}: episode {int(ids[negative[0]])} has a negative seed;"
                           " env.reset takes seeds of 0 or more")
    huge = [i for i, seed in enumerate(cols["seed"]) if seed is not None and int(seed) > INT64_MAX]
    if huge:
        raise DatasetError(f"{path}: episode {int(ids[huge[0]])} has the seed {int(cols['seed'][huge[0]])}, beyond"
                           " 2**63-1; the file is corrupt or was edited")
    lengths = np.asarray(cols["length"], np.int64)
    if (lengths < 1).any():
        raise DatasetError(f"{path}: episode {int(ids[int(np.flatnonzero(lengths < 1)[0])])} has no steps;"
                           " every episode takes at least one action")
    limit = getattr(spec, "max_episode_steps", None)
    if limit and (lengths > limit).any():
        i = int(np.flatnonzero(lengths > limit)[0])
        raise DatasetError(f"{path}: episode {int(ids[i])} has {int(lengths[i])} steps, more than {env_id}'s time limit"
                           f" of {limit} (max_episode_steps): no episode of the env is that long; the file is corrupt"
                           " or was recorded on another version of the env")
    if "collected_at_timestep" in cols:
        timesteps = np.asarray(cols["collected_at_timestep"], np.int64)
        if (timesteps < -1).any():
            i = int(np.flatnonzero(timesteps < -1)[0])
            raise DatasetError(f"{path}: episode {int(ids[i])}'s collected_at_timestep is {int(timesteps[i])}; it is"
                               " a training timestep (0 or more) or -1 for the final agent; the file is corrupt")


# -- Arrow types, checked before any value is converted ------------------------------------------
REFUSAL_FIX = "the file was edited or not written by xrl: re-collect it with `xrl collect`"


def _is_list(t) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t)


def _is_string(t) -> bool:
    if pa.types.is_dictionary(t):
        t = t.value_type
    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _expected_types(continuous: bool, version: int) -> dict:
    """Column -> (what it must be, in words; the test of its Arrow type)."""
    def ints(t):
        return pa.types.is_integer(t)

    def floats(t):
        return pa.types.is_floating(t)

    def list_of(inner):
        return lambda t: _is_list(t) and inner(t.value_type)

    return {
        "episode_id": ("an integer type (int64)", ints),
        "seed": ("an integer type (int64)", (lambda t: ints(t) or pa.types.is_null(t)) if version >= 3 else ints),
        "observations": ("a list of lists of floats (list<list<float32>>)", list_of(list_of(floats))),
        "actions": ("a list of lists of floats (list<list<float32>>)", list_of(list_of(floats))) if continuous else
                   ("a list of integers (list<int64>): discrete actions are whole numbers", list_of(ints)),
        "rewards": ("a list of floats (list<float64>)", list_of(floats)),
        "terminated": ("bool", pa.types.is_boolean),
        "truncated": ("bool", pa.types.is_boolean),
        "return": ("a float type (float64)", floats),
        "length": ("an integer type (int64)", ints),
        "collected_at_timestep": ("an integer type (int64)", ints),
        "policy": ("string", lambda t: _is_string(t) or pa.types.is_null(t)),
        "checkpoint_ids": ("a list of integers (list<int64>)", list_of(ints)),
        "checkpoint_starts": ("a list of integers (list<int64>)", list_of(ints)),
    }


def check_arrow_schema(path, schema, continuous: bool, version: int) -> None:
    """Refuse a file whose columns have Arrow types the schema does not allow, before any value is read:
    converting first would turn discrete actions 0.7 into 0, the string "False" into True, "12" into 12."""
    expected = _expected_types(continuous, version)
    for name in schema.names:
        if name not in expected:
            continue
        what, fits = expected[name]
        t = schema.field(name).type
        if not fits(t):
            raise DatasetError(f"{path}: column {name!r} holds {t}, where the dataset schema has {what}; {REFUSAL_FIX}")


# Columns whose every row must have a value (a null seed is refused by its own check: allowed from version 3).
REQUIRED_VALUES = ("episode_id", "observations", "actions", "rewards", "terminated", "truncated", "return", "length",
                   "collected_at_timestep", "checkpoint_ids", "checkpoint_starts")


def _combined(arr):
    if isinstance(arr, pa.ChunkedArray):
        return arr.combine_chunks() if arr.num_chunks != 1 else arr.chunk(0)
    return arr


def _null_rows(arr) -> np.ndarray:
    """Per row of ``arr``: whether it, or any value inside it (lists of lists), is null."""
    rows = np.zeros(len(arr), bool)
    if arr.null_count:
        rows |= np.asarray(arr.is_null().to_pylist(), bool)
    if _is_list(arr.type):
        offsets = np.asarray(arr.offsets.to_pylist() if arr.offsets.null_count else arr.offsets, np.int64)
        child = arr.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))
        inner = _null_rows(child) if (child.null_count or _is_list(child.type)) else None
        if inner is not None and inner.any():
            positions = np.flatnonzero(inner) + offsets[0]
            rows[np.unique(np.searchsorted(offsets, positions, side="right") - 1)] = True
    return rows


def _has_nulls(arr) -> bool:
    if arr.null_count:
        return True
    if _is_list(arr.type):
        return _has_nulls(arr.values)
    return False


def _integer_leaves(arr):
    """The integer values of ``arr`` (its list children, down to the integers)."""
    while _is_list(arr.type):
        arr = arr.values
    return arr


def check_arrow_values(path, table) -> None:
    """Refuse nulls where every episode needs a value and integers beyond int64 (uint64 2**64-1), naming
    the column and the episode; the types are checked already (:func:`check_arrow_schema`)."""
    ids = None
    if "episode_id" in table.column_names:
        id_col = _combined(table.column("episode_id"))
        if not id_col.null_count:
            ids = id_col

    def episode(row: int) -> str:
        if ids is None:
            return f"the episode in row {row}"
        value = ids[row].as_py()
        return f"episode {value}" if value is not None and value <= INT64_MAX else f"the episode in row {row}"

    for name in table.column_names:
        arr = _combined(table.column(name))
        if name in REQUIRED_VALUES and _has_nulls(arr):
            row = int(np.flatnonzero(_null_rows(arr))[0])
            raise DatasetError(f"{path}: {episode(row)} has a null (missing) value in column {name!r}, which every"
                               f" episode must hold; {REFUSAL_FIX}")
        leaves = _integer_leaves(arr)
        if pa.types.is_uint64(leaves.type) and len(leaves):
            values = np.asarray(leaves.fill_null(0) if leaves.null_count else leaves, np.uint64)
            if values.max() > INT64_MAX:
                where = np.flatnonzero(values > INT64_MAX)[0]
                row = int(where) if not _is_list(arr.type) else None
                at = episode(row) if row is not None else "an episode"
                raise DatasetError(f"{path}: {at} has {int(values[where])} in column {name!r}, beyond the largest"
                                   f" value xrl stores (2**63-1); {REFUSAL_FIX}")
