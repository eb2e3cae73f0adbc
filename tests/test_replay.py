"""Replay determinism: a recorded episode, reset with its seed and stepped, reproduces bit for bit."""

import numpy as np
import pytest
from _metrics_fakes import RandomPolicy

from xrl_core.training.collect import run_episodes
from xrl_core.envs.spec import ENVS, get_env_spec, make_env
from xrl_core.foundations.errors import ReplayMismatchError, StepOutOfRangeError
from xrl_core.envs.replay import restore_state, verify_replay
from xrl_core.envs.state_routes import ROUTES
from xrl_core.data.trajectory import Trajectory


@pytest.fixture(scope="module", params=ENVS.names())
def episodes(request):
    env_id = request.param
    return env_id, run_episodes(RandomPolicy(env_id), env_id, seeds=[3, 4, 5])


def test_two_envs_one_seed_agree_at_every_step(episodes):
    env_id, trajs = episodes
    for traj in trajs:
        verify_replay(traj, env_id)


def test_every_route_restores_the_recorded_observation(episodes):
    env_id, trajs = episodes
    traj = trajs[0]
    routes = ["replay"] + ([get_env_spec(env_id).state_route] if get_env_spec(env_id).state_route != "replay" else [])
    for route in routes:
        for t in (0, traj.length // 2, traj.length):
            env, obs = restore_state(traj, t, env_id, route=route)
            assert np.array_equal(obs, traj.observations[t])
            env.close()


def test_acrobot_direct_route_continues_exactly_like_the_original():
    env_id = "Acrobot-v1"
    traj = run_episodes(RandomPolicy(env_id, 1), env_id, seeds=[11])[0]
    t = traj.length // 2
    env, _ = restore_state(traj, t, env_id, route="acrobot_state")
    for i in range(t, traj.length):
        obs, reward, terminated, truncated, _ = env.step(traj.actions[i])
        assert np.array_equal(obs, traj.observations[i + 1])
        assert reward == traj.rewards[i]
    assert (terminated, truncated) == (traj.terminated, traj.truncated)


def test_time_limit_counts_from_episode_start():
    env_id = "Acrobot-v1"
    traj = run_episodes(RandomPolicy(env_id, 2), env_id, seeds=[12])[0]
    assert traj.truncated and traj.length == 500  # a random Acrobot policy does not reach the goal
    probe = make_env(env_id)
    routes = [name for name, route in ROUTES.items() if route.supports(probe)]
    probe.close()
    assert "classic_state" in routes and "acrobot_state" in routes and "mujoco_state" not in routes
    for route in routes:
        env, _ = restore_state(traj, 490, env_id, route=route)
        for steps in range(1, 11):
            _, _, terminated, truncated, _ = env.step(traj.actions[489 + steps])
            if terminated or truncated:
                break
        # The original was truncated at step 500, so the restored copy must be too, after 10 steps.
        assert (steps, terminated, truncated) == (10, False, True)


def test_step_outside_the_trajectory_is_refused(episodes):
    env_id, trajs = episodes
    with pytest.raises(StepOutOfRangeError, match="outside episode"):
        restore_state(trajs[0], trajs[0].length + 1, env_id)
    with pytest.raises(StepOutOfRangeError):
        restore_state(trajs[0], -1, env_id)


def test_a_tampered_episode_is_detected():
    env_id = "LunarLander-v3"
    traj = run_episodes(RandomPolicy(env_id), env_id, seeds=[7])[0]
    actions = traj.actions.copy()
    actions[0] = (actions[0] + 1) % 4
    forged = Trajectory(traj.episode_id, traj.seed, traj.observations, actions, traj.rewards, traj.terminated, traj.truncated)
    with pytest.raises(ReplayMismatchError):
        verify_replay(forged, env_id)
