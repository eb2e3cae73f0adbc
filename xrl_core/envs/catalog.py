"""The env ids a picker offers: every env xrl registers, then each id of the installed Gymnasium
whose env xrl can handle (flat Box observations, Discrete actions numbered from 0 or
one-dimensional Box actions, a time limit).

Gymnasium's registry does not say an env's spaces, so each candidate is made once per process
(about 0.3 s for the 60-odd ids of Gymnasium 1.x); an id whose env cannot be made here (a missing
optional dependency such as MuJoCo or JAX) is left out.
"""

from __future__ import annotations

import warnings

import gymnasium as gym

from xrl_core.envs.spec import ENVS, _route_mujoco_warnings, known_env_ids


def _candidates() -> list[str]:
    return list(known_env_ids())  # the registered ids, then every id in Gymnasium's registry (env modules loaded)


def handles_spaces(obs_space, act_space) -> bool:
    """Whether xrl reads these spaces: a flat Box of observations; Discrete (from 0) or flat Box actions."""
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        return False
    if isinstance(act_space, gym.spaces.Discrete):
        return int(act_space.start) == 0
    return isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1


_CHECKED: dict[str, bool] = {}


def _usable(env_id: str) -> bool:
    if env_id not in _CHECKED:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # deprecation notices of old versions, not ours to show
                if not gym.spec(env_id).max_episode_steps:
                    _CHECKED[env_id] = False
                    return False

                _route_mujoco_warnings(gym.spec(env_id).entry_point)  # not into a MUJOCO_LOG.TXT here
                env = gym.make(env_id)
                try:
                    _CHECKED[env_id] = handles_spaces(env.observation_space, env.action_space)
                finally:
                    env.close()
        except Exception:  # noqa: BLE001 - an env that cannot be made here is simply not offered
            _CHECKED[env_id] = False
    return _CHECKED[env_id]


def pickable_env_ids() -> list[str]:
    """Registered envs first (as registered), then every usable Gymnasium id, sorted."""
    registered = list(ENVS.names())
    return registered + [i for i in _candidates() if i not in registered and _usable(i)]
