"""Loading SB3 zips: algorithms, foreign versions, space checks, batched access."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

from xrl_core.agents import load_agent
from xrl_core.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError


def test_tiny_ppo_loads_with_batched_values_and_probs(tiny_run):
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    assert agent.algorithm == "PPO"
    obs = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    assert agent.act(obs).shape == (5,)
    assert agent.values(obs).shape == (5,)
    p = agent.action_probs(obs)
    assert p.shape == (5, 4) and np.allclose(p.sum(axis=1), 1)
    # Sampling with given noise is a pure function of the noise.
    u = np.linspace(0.01, 0.99, 5)
    assert np.array_equal(agent.act(obs, deterministic=False, noise=u), agent.act(obs, deterministic=False, noise=u))


def test_continuous_probs_over_the_grid(tiny_run):
    run = tiny_run("LunarLanderContinuous-v3")
    agent = load_agent(run.agent_path, "LunarLanderContinuous-v3")
    obs = np.zeros((3, 8), np.float32)
    p = agent.action_probs(obs)
    assert p.shape == (3, 9) and np.allclose(p.sum(axis=1), 1) and np.all(p > 0)
    a = agent.act(obs)
    assert a.shape == (3, 2) and np.all(np.abs(a) <= 1)


def test_not_a_zip(tmp_path):
    f = tmp_path / "agent.zip"
    f.write_text("not a zip")
    with pytest.raises(AgentLoadError, match="not a zip file"):
        load_agent(f, "Acrobot-v1")
    z = tmp_path / "other.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(AgentLoadError, match="no 'data' entry"):
        load_agent(z, "Acrobot-v1")
    with pytest.raises(AgentLoadError, match="does not exist"):
        load_agent(tmp_path / "missing.zip", "Acrobot-v1")


def test_agent_for_another_env(tiny_run):
    run = tiny_run("LunarLanderContinuous-v3")
    with pytest.raises(SpaceMismatchError, match="acts in Box"):
        load_agent(run.agent_path, "LunarLander-v3")
    with pytest.raises(SpaceMismatchError, match="observes"):
        load_agent(run.agent_path, "Acrobot-v1")


def test_unsupported_action_space(tmp_path):
    from stable_baselines3 import PPO

    class MultiEnv(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (8,), np.float32)
        action_space = gym.spaces.MultiDiscrete([2, 2])

        def reset(self, *, seed=None, options=None):
            return np.zeros(8, np.float32), {}

        def step(self, action):
            return np.zeros(8, np.float32), 0.0, True, False, {}

    PPO("MlpPolicy", MultiEnv(), n_steps=64, batch_size=32, device="cpu").save(tmp_path / "multi.zip")
    with pytest.raises(UnsupportedSpaceError, match="not supported"):
        load_agent(tmp_path / "multi.zip", "LunarLander-v3")


def test_zip_from_another_version_with_unreadable_schedules_loads(tiny_run, tmp_path):
    run = tiny_run("Acrobot-v1")
    src, dst = run.agent_path, tmp_path / "foreign.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            payload = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(payload)
                for key in ("learning_rate", "lr_schedule", "clip_range"):
                    if isinstance(data.get(key), dict):
                        data[key][":serialized:"] = "gAWVbm90IGEgcGlja2xl"  # bytes that do not unpickle
                payload = json.dumps(data).encode()
            zout.writestr(item, payload)
    agent = load_agent(dst, "Acrobot-v1")
    assert agent.act(np.zeros((1, 6), np.float32)).shape == (1,)


@pytest.mark.parametrize("algo", ["A2C", "DQN"])
def test_other_algorithms_load(tmp_path, algo):
    import stable_baselines3 as sb3

    kwargs = {"n_steps": 8} if algo == "A2C" else {"learning_starts": 0, "buffer_size": 100}
    model = getattr(sb3, algo)("MlpPolicy", "Acrobot-v1", device="cpu", **kwargs)
    model.learn(16)
    model.save(tmp_path / "a.zip")
    agent = load_agent(tmp_path / "a.zip", "Acrobot-v1")
    assert agent.algorithm == algo
    obs = np.zeros((2, 6), np.float32)
    assert agent.values(obs).shape == (2,)
    assert np.allclose(agent.action_probs(obs).sum(axis=1), 1)
    if algo == "DQN":
        assert agent.q_values(obs).shape == (2, 3)
    else:
        with pytest.raises(UnsupportedSpaceError, match="no Q-network"):
            agent.q_values(obs)
    # Given explicitly, the algorithm is taken as is.
    assert load_agent(tmp_path / "a.zip", "Acrobot-v1", algorithm=algo.lower()).algorithm == algo
