"""Loading SB3 zips: algorithms, foreign versions, space checks, batched access."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.foundations.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError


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


def test_continuous_probs_are_the_gaussians_density_at_the_grid_points_normalized(tiny_run):
    """Known answer (METHOD.md, continuous actions): pi(k | o) = N(g_k; mu(o), diag sigma^2) / sum_j N(g_j; ...),
    worked out here from the policy's own mean and standard deviation with the normal density formula."""
    import torch

    run = tiny_run("LunarLanderContinuous-v3")
    agent = load_agent(run.agent_path, "LunarLanderContinuous-v3")
    obs = np.random.default_rng(1).normal(size=(4, 8)).astype(np.float32)
    with torch.no_grad():
        dist = agent.model.policy.get_distribution(torch.as_tensor(obs)).distribution
        mu, sigma = dist.mean.numpy().astype(np.float64), dist.stddev.numpy().astype(np.float64)
    grid = agent.spec.action_grid.astype(np.float64)  # (9, 2)
    z = (grid[None, :, :] - mu[:, None, :]) / sigma[:, None, :]
    density = np.prod(np.exp(-0.5 * z ** 2) / (np.sqrt(2 * np.pi) * sigma[:, None, :]), axis=2)
    np.testing.assert_allclose(agent.action_probs(obs), density / density.sum(axis=1, keepdims=True), rtol=1e-5)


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


@pytest.fixture(scope="module")
def continuous_agents(tmp_path_factory):
    """SAC and TD3 on the continuous lander, a few updates each (their zips, as SB3 saves them)."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.noise import NormalActionNoise

    out = tmp_path_factory.mktemp("continuous")
    models = {}
    for algo in ("SAC", "TD3"):
        extra = {"action_noise": NormalActionNoise(np.zeros(2), 0.1 * np.ones(2))} if algo == "TD3" else {}
        model = getattr(sb3, algo)("MlpPolicy", "LunarLanderContinuous-v3", device="cpu", seed=0, learning_starts=20,
                                   batch_size=16, buffer_size=200, policy_kwargs={"net_arch": [16, 16]}, **extra)
        model.learn(40)
        model.save(out / f"{algo}.zip")
        models[algo] = (out / f"{algo}.zip", model)
    return models


@pytest.mark.parametrize("algo", ["SAC", "TD3"])
def test_sac_and_td3_load_restricted_and_act_as_sb3(continuous_agents, algo):
    import torch

    path, model = continuous_agents[algo]
    agent = load_agent(path, "LunarLanderContinuous-v3")  # TD3's pickled action_noise is never unpickled
    trusted = load_agent(path, "LunarLanderContinuous-v3", trust=True)
    assert agent.algorithm == algo and agent.has_q and not agent.has_critic
    obs = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(agent.act(obs), expected)
    for f in ("values", "action_probs", "q_values"):
        assert np.array_equal(getattr(agent, f)(obs), getattr(trusted, f)(obs))
    q = agent.q_values(obs)
    assert q.shape == (5, 9) and np.array_equal(agent.values(obs), q.max(axis=1))
    # The grid point (+1, -1) in the critics' own terms: actions scaled to [-1, 1] (here the same).
    with torch.no_grad():
        o, a = torch.as_tensor(obs), torch.tensor([[1.0, -1.0]]).repeat(5, 1)
        q1, q2 = (x.numpy().ravel() for x in model.policy.critic(o, a))
    k = [tuple(g) for g in agent.spec.action_grid].index((1.0, -1.0))
    np.testing.assert_allclose(q[:, k], np.minimum(q1, q2) if algo == "SAC" else q1, rtol=1e-6)
    p = agent.action_probs(obs)
    assert p.shape == (5, 9) and np.allclose(p.sum(axis=1), 1)


def test_sac_samples_its_squashed_gaussian_with_the_given_noise(continuous_agents):
    import torch

    path, model = continuous_agents["SAC"]
    agent = load_agent(path, "LunarLanderContinuous-v3")
    rng = np.random.default_rng(3)
    obs, noise = rng.normal(size=(4, 8)).astype(np.float32), rng.standard_normal((4, 2))
    with torch.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(torch.as_tensor(obs))
        expected = np.tanh(mean.numpy() + np.exp(log_std.numpy()) * noise.astype(np.float32))
    sampled = agent.act(obs, deterministic=False, noise=noise)
    np.testing.assert_allclose(sampled, expected, rtol=1e-5, atol=1e-6)
    assert not np.array_equal(sampled, agent.act(obs))
    # A row depends on its own observation and noise only: padding the batch with anything else keeps it.
    pad_a = agent.act(np.concatenate([obs, np.zeros((4, 8), np.float32)]), deterministic=False,
                      noise=np.concatenate([noise, np.zeros((4, 2))]))[:4]
    pad_b = agent.act(np.concatenate([obs, rng.normal(size=(4, 8)).astype(np.float32)]), deterministic=False,
                      noise=np.concatenate([noise, rng.standard_normal((4, 2))]))[:4]
    assert np.array_equal(pad_a, pad_b)


def test_one_implementation_per_kind_chosen_at_construction(continuous_agents, tiny_run):
    from xrl_core.agents.kinds import (
        KINDS,
        DeterministicActorQ,
        GaussianActorCritic,
        SquashedGaussianActorQ,
        make_kind,
    )
    from xrl_core.envs.spec import get_env_spec

    assert type(load_agent(continuous_agents["SAC"][0], "LunarLanderContinuous-v3").kind) is SquashedGaussianActorQ
    assert type(load_agent(continuous_agents["TD3"][0], "LunarLanderContinuous-v3").kind) is DeterministicActorQ
    ppo = load_agent(tiny_run("LunarLanderContinuous-v3").agent_path, "LunarLanderContinuous-v3")
    assert type(ppo.kind) is GaussianActorCritic
    assert {a for a, _ in KINDS} == {"PPO", "A2C", "DQN", "SAC", "TD3"}
    with pytest.raises(UnsupportedSpaceError, match="does not support DQN agents with continuous actions.*SAC"):
        make_kind(ppo.model, get_env_spec("LunarLanderContinuous-v3"), "DQN")


def test_native_q_is_offered_for_agents_with_their_own_q():
    from xrl_core.explain.metric_choice import runnable_q_estimators

    for algo in ("DQN", "SAC", "TD3"):
        assert runnable_q_estimators(algo, 10)["native"] is None
    for algo in ("PPO", "A2C"):
        assert "DQN, SAC, TD3" in runnable_q_estimators(algo, 10)["native"]


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3", "Acrobot-v1"])
def test_actor_critic_acts_with_the_bits_of_sb3s_distribution(env_id):
    """The engine's shortcut (the network's outputs, no distribution objects) gives SB3's bits:
    probabilities, greedy actions and Gaussian means, on every recorded observation of the
    bundled agent, in the padded batches the rollout engine uses."""
    import torch

    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.engines.lockstep import BATCH, pad_rows

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    if agent.algorithm not in ("PPO", "A2C"):
        pytest.skip(f"the bundled {env_id} agent is a {agent.algorithm}")
    obs = np.concatenate([t.observations for t in load_dataset(b.dataset("training"), env_id=env_id).trajectories])
    policy, space = agent.model.policy, agent.model.action_space
    with torch.no_grad():
        for i in range(0, len(obs), BATCH * 16):  # every 16th batch: 20k observations, all kinds of states
            x = torch.as_tensor(pad_rows(np.ascontiguousarray(obs[i:i + BATCH], dtype=np.float32), BATCH))
            dist = policy.get_distribution(x).distribution
            if agent.spec.is_continuous:
                expected = np.clip(dist.mean.numpy(), space.low, space.high).astype(np.float32)
                assert np.array_equal(agent.act(x.numpy()).view(np.uint32), expected.view(np.uint32))
            else:
                probs = dist.probs.numpy().astype(np.float64)
                acting = agent.kind._probs(x).numpy().astype(np.float64)  # what act() samples from
                assert np.array_equal(acting.view(np.uint64), probs.view(np.uint64))
                assert np.array_equal(agent.act(x.numpy()), probs.argmax(axis=1))


def _numpy_mlp(layers, x):
    """A Sequential of Linear and Tanh/ReLU layers evaluated in numpy float64: the reference."""
    import torch

    for layer in layers:
        if isinstance(layer, torch.nn.Linear):
            x = x @ layer.weight.detach().numpy().astype(np.float64).T + layer.bias.detach().numpy().astype(np.float64)
        elif isinstance(layer, torch.nn.Tanh):
            x = np.tanh(x)
        elif isinstance(layer, torch.nn.ReLU):
            x = np.maximum(x, 0.0)
        else:
            raise AssertionError(f"unexpected layer {layer}")
    return x


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "Acrobot-v1"])
def test_analysis_evaluates_the_networks_in_float64(env_id):
    """V and pi (what is scored and ranked) come from a float64 copy of the weights on float64 inputs:
    they equal a numpy float64 evaluation to float64 rounding, far nearer than float32's (~1e-7),
    while the acting path keeps the agent's float32 network, and the copy follows a change of weights."""
    import torch

    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    obs = np.concatenate([t.observations for t in load_dataset(b.dataset("frozen"), env_id=env_id).trajectories])[:3000]
    policy = agent.model.policy
    x = obs.astype(np.float64)
    value = (_numpy_mlp([policy.value_net], _numpy_mlp(policy.mlp_extractor.value_net, x))).reshape(-1)
    logits = _numpy_mlp([policy.action_net], _numpy_mlp(policy.mlp_extractor.policy_net, x))
    probs = np.exp(logits - logits.max(axis=1, keepdims=True))
    probs /= probs.sum(axis=1, keepdims=True)
    v = agent.values(obs)
    np.testing.assert_allclose(v, value, rtol=1e-12, atol=1e-12 * np.abs(value).max())
    np.testing.assert_allclose(agent.action_probs(obs), probs, rtol=1e-10, atol=1e-14)
    with torch.no_grad():
        v32 = policy.predict_values(torch.as_tensor(obs)).numpy().reshape(-1).astype(np.float64)
    assert np.abs(v32 - value).max() > 1e3 * np.abs(v - value).max()  # float32 is visibly coarser
    assert all(p.dtype == torch.float32 for p in policy.parameters())  # acting is untouched
    with torch.no_grad():  # weights written in place: the float64 copy is made again
        policy.value_net.bias.add_(1.0)
    np.testing.assert_allclose(agent.values(obs), v + 1.0, rtol=1e-12)
