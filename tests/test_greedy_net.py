"""The numpy copy of a greedy policy: known answers, its error bound against torch, what it supports.

Why ``SOFTMAX_ULPS`` suffices (the module's claim). torch's actor-critic action is the first argmax
of ``softmax(l - logsumexp(l))`` in float32. Let ``g = l_top - l_j > 0`` be torch's float32 logit
lead and ``S = max|l| + log K + 1`` (at least ``|logsumexp|``). Subtracting the logsumexp moves a
difference by at most ``4 u S``; subtracting the max then gives ``d_j <= -(g - 4uS)(1 - u)`` and
``d_top = 0``, ``exp(0) = 1``. A float32 exp within 2 ulps and one division (or a multiply by the
reciprocal) keep ``p_j < p_top`` once ``exp(d_j) <= 1 - 12u``, that is once ``g >= 4uS + 14u``.
The engine asks for ``128 u S``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from xrl_core.engines.numpy_policy import GreedyNet, _layers, greedy_net


def _net(*layers, softmax=True, **kw) -> GreedyNet:
    return GreedyNet(tuple((np.asarray(W, np.float32), np.asarray(b, np.float32), a) for W, b, a in layers), softmax, **kw)


def test_known_answers_a_tie_is_never_certain_and_a_clear_lead_is():
    # One linear layer: logits = obs @ W. Row 0: [1, 1, 0] (a tie); row 1: [1, 0.5, 0]; row 2: [0, 0, 3].
    net = _net((np.eye(3), np.zeros(3), ""), softmax=False)
    actions, certain = net.act(np.array([[1, 1, 0], [1, 0.5, 0], [0, 0, 3]], np.float32))
    assert actions.tolist()[1:] == [0, 2]
    assert certain.tolist() == [False, True, True]


def test_a_lead_of_a_few_ulps_is_certain_for_a_q_network_but_not_under_softmax():
    lead = np.float32(1.0) + np.float32(2e-6)  # 16 float32 ulps above 1
    obs = np.array([[lead, 1.0]], np.float32)
    q = _net((np.eye(2), np.zeros(2), ""), softmax=False)
    pi = _net((np.eye(2), np.zeros(2), ""), softmax=True)
    assert q.act(obs)[1].tolist() == [True]  # argmax of the outputs: any exact lead is a lead
    assert pi.act(obs)[1].tolist() == [False]  # float32 softmax may round the two probabilities alike


def test_the_extra_margin_turns_every_row_to_doubt():
    net = _net((np.eye(2), np.zeros(2), ""), softmax=False, margin=1e9)
    assert not net.act(np.array([[5, 0], [0, 5]], np.float32))[1].any()


def test_nan_observations_are_never_certain():
    net = _net((np.eye(2), np.zeros(2), "tanh"), (np.eye(2), np.zeros(2), ""))
    assert net.act(np.array([[np.nan, 0.0]], np.float32))[1].tolist() == [False]


def _torch_logits(net: GreedyNet, obs: np.ndarray) -> np.ndarray:
    mods = []
    for W, b, a in net.layers:
        lin = torch.nn.Linear(W.shape[0], W.shape[1])
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(W.T.copy()))
            lin.bias.copy_(torch.from_numpy(b))
        mods += [lin] + ([torch.nn.Tanh()] if a == "tanh" else [torch.nn.ReLU()] if a == "relu" else [])
    with torch.no_grad():
        return torch.nn.Sequential(*mods)(torch.from_numpy(obs)).numpy()


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("seed", range(4))
def test_torch_stays_within_the_bound_and_certain_rows_pick_torchs_action(activation, seed):
    rng = np.random.default_rng(seed)
    sizes = [8, 64, 64, 4]
    layers = [(rng.normal(0, 3 / np.sqrt(i), (i, o)), rng.normal(0, 1, o), activation if k < 2 else "")
              for k, (i, o) in enumerate(zip(sizes, sizes[1:]))]
    for softmax in (False, True):
        net = _net(*layers, softmax=softmax)
        obs = (rng.normal(0, 4, (512, 8))).astype(np.float32)
        for rows in (obs, obs[:256], obs[:7]):  # torch's kernels differ with the batch size
            got = _torch_logits(net, rows)
            h = rows.astype(np.float64)
            inputs = [h]
            for W, b, a in net.layers:
                z = h @ W.astype(np.float64) + b.astype(np.float64)
                h = np.tanh(z) if a == "tanh" else np.maximum(z, 0) if a == "relu" else z
                inputs.append(h)
            logits = inputs.pop()
            assert np.all(np.abs(got - logits) <= net.torch_error(inputs, logits))
            actions, certain = net.act(rows)
            torch_actions = (_agent_softmax(got) if softmax else got).argmax(axis=1)
            assert np.array_equal(actions[certain], torch_actions[certain])
            assert certain.mean() > 0.9


def test_greedy_net_copies_the_bundled_discrete_agents_and_agrees_with_them():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.engines.lockstep import BATCH, pad_rows

    for env_id in ("LunarLander-v3", "Acrobot-v1"):
        b = bundled(env_id)
        agent = load_agent(b.agent, env_id)
        net = greedy_net(agent)
        assert net is not None and net.softmax and net.n_actions == agent.spec.n_actions
        obs = np.concatenate([t.observations for t in load_dataset(b.dataset("frozen"), env_id=env_id).trajectories])
        obs = obs[:: max(1, len(obs) // 4096)].astype(np.float32)
        for start in range(0, len(obs), BATCH):
            rows = obs[start:start + BATCH]
            actions, certain = net.act(rows)
            want = agent.act(pad_rows(rows, BATCH))[: len(rows)]
            assert np.array_equal(actions[certain], want[certain])
        assert net.act(obs)[1].mean() > 0.99


def test_greedy_net_refuses_what_it_cannot_copy(tmp_path):
    import stable_baselines3 as sb3

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    assert greedy_net(load_agent(bundled("LunarLanderContinuous-v3").agent, "LunarLanderContinuous-v3")) is None
    assert _layers([torch.nn.Linear(2, 2), torch.nn.LayerNorm(2)]) is None  # a module it does not know
    assert _layers([torch.nn.Linear(2, 2), torch.nn.Tanh(), torch.nn.Tanh()]) is None
    model = sb3.DQN("MlpPolicy", "Acrobot-v1", device="cpu", learning_starts=0, buffer_size=100)
    model.save(tmp_path / "dqn.zip")
    agent = load_agent(tmp_path / "dqn.zip", "Acrobot-v1")
    net = greedy_net(agent)
    assert net is not None and not net.softmax
    obs = np.random.default_rng(0).normal(size=(64, 6)).astype(np.float32)
    actions, certain = net.act(obs)
    assert np.array_equal(actions[certain], agent.act(obs)[certain]) and certain.mean() > 0.9


def test_the_batch_bound_covers_every_rows_element_wise_bound():
    """The batch's bound is the one bound taken at a row of the batch's largest |values|, unit by unit:
    never below any row's element-wise bound (on one logit, and on the sum of two), tanh and ReLU
    networks, weights from 1e-6 to 100, |obs| from 0 to 1e20 (where float64 once lost a shortcut's
    small part), and tight: the largest row's bound is not far below it."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(120):
        depth = int(rng.integers(1, 5))
        sizes = [int(rng.integers(1, 40))] + [int(rng.integers(1, 80)) for _ in range(depth - 1)] + [int(rng.integers(2, 9))]
        hidden = "tanh" if rng.integers(2) else "relu"
        layers = [(rng.standard_normal((sizes[k], sizes[k + 1])) * 10 ** rng.uniform(-6, 2),
                   rng.standard_normal(sizes[k + 1]) * 10 ** rng.uniform(-8, 2), hidden if k < depth - 1 else "")
                  for k in range(depth)]
        net = _net(*layers, softmax=bool(rng.integers(2)))
        for mag in (0.0, 1e-3, 1.0, 1e2, 1e5, 1e10, 1e20):
            obs = np.clip(rng.uniform(-1, 1, (20, sizes[0])) * mag, -mag, mag).astype(np.float32)
            obs[0] = np.float32(mag) * np.sign(rng.standard_normal(sizes[0]))
            logits, inputs = net._forward(obs, keep=True)
            element = net.torch_error(inputs, logits)
            _, _, _, err, pair, _ = net._logits_and_error(obs)
            if not np.isfinite(element).all():
                assert not np.isfinite(err)
                continue
            two = np.sort(element, axis=1)[:, -2:].sum(axis=1) if element.shape[1] > 1 else 2 * element[:, 0]
            assert err * (1 + 1e-12) >= element.max() and pair * (1 + 1e-12) >= two.max()  # to float64 rounding
            checked += 1
    assert checked > 500


@pytest.mark.parametrize("margin", [0.0, 1e-3, 1e9])
def test_a_copys_tick_gives_acts_actions_and_rows_in_doubt(margin):
    """``tick`` (the tree engine's per-tick call) is ``act`` in another form: the actions, and the rows
    that are not certain, or None where every row is."""
    rng = np.random.default_rng(3)
    sizes = [8, 64, 64, 4]
    layers = [(rng.normal(0, 3 / np.sqrt(i), (i, o)), rng.normal(0, 1, o), "tanh" if k < 2 else "")
              for k, (i, o) in enumerate(zip(sizes, sizes[1:]))]
    net = dataclasses.replace(_net(*layers), margin=margin)
    obs = rng.normal(0, 2, (40, 8)).astype(np.float32)
    obs[5] = np.nan  # never certain
    actions, certain = net.act(obs)
    ticked, unsure = net.tick(obs)
    assert np.array_equal(ticked, actions) and ticked.dtype == np.int64
    assert unsure is not None and unsure.tolist() == np.flatnonzero(~certain).tolist()
    if margin == 0.0:
        assert 5 in unsure.tolist() and len(unsure) < 5
    assert net.tick(obs[6:8])[1] is None or margin > 0


def test_sums_that_could_overflow_float32_are_never_certain():
    # torch's logits are -inf and +inf (its probabilities NaN); the float64 copy's are finite.
    for softmax in (True, False):
        net = _net((np.array([[-2.0, 2.0]]), np.zeros(2), ""), softmax=softmax)
        assert net.act(np.array([[3e38], [1.0]], np.float32))[1].tolist() == [False, False]  # one batch bound
        assert net.act(np.array([[1.0]], np.float32))[1].tolist() == [True]


def test_a_normalized_agent_is_copied_with_its_normalizer():
    from xrl_core.agents.vecnormalize import ObsNormalizer

    rng = np.random.default_rng(7)
    norm = ObsNormalizer(mean=rng.normal(size=3), var=rng.uniform(0.5, 4, 3), clip_obs=5.0, epsilon=1e-8)
    net = _net((rng.normal(size=(3, 16)), rng.normal(size=16), "tanh"), (rng.normal(size=(16, 3)), np.zeros(3), ""),
               normalizer=norm)
    obs = rng.normal(0, 3, (400, 3)).astype(np.float32)
    got = _torch_logits(net, norm(obs))
    actions, certain = net.act(obs)
    assert np.array_equal(actions[certain], _agent_softmax(got).argmax(axis=1)[certain]) and certain.mean() > 0.9


def _agent_softmax(logits: np.ndarray) -> np.ndarray:
    """The actor-critic's probabilities as xrl_core.agents.kinds computes them."""
    t = torch.from_numpy(logits)
    return torch.softmax(t - t.logsumexp(dim=-1, keepdim=True), dim=-1).numpy()


def test_reduced_precision_matmuls_turn_the_copy_off():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    agent = load_agent(bundled("LunarLander-v3").agent, "LunarLander-v3")
    assert greedy_net(agent) is not None
    old = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")  # bf16 on CPUs that have it: beyond the bound
        assert greedy_net(agent) is None
    finally:
        torch.set_float32_matmul_precision(old)
    assert greedy_net(agent) is not None


def test_subclasses_that_may_compute_otherwise_are_not_copied():
    import copy

    from stable_baselines3.common.torch_layers import MlpExtractor

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    class Shifted(MlpExtractor):
        def forward_actor(self, features):
            return super().forward_actor(features) + 1.0

    agent = copy.deepcopy(load_agent(bundled("LunarLander-v3").agent, "LunarLander-v3"))
    agent.model.policy.mlp_extractor.__class__ = Shifted
    assert greedy_net(agent) is None
    agent.model.policy.mlp_extractor.__class__ = MlpExtractor
    assert greedy_net(agent) is not None
    del agent.model.policy.mlp_extractor.policy_net  # an extractor of another shape: refused, not raised
    assert greedy_net(agent) is None
    assert _layers([torch.nn.Linear(2, 2), type("MyTanh", (torch.nn.Tanh,), {})()]) is None
    assert _layers([torch.nn.Linear(2, 2).double()]) is None  # float64 weights: another arithmetic


def test_sampled_actions_match_the_agents_own_draws_where_certain(tmp_path):
    import stable_baselines3 as sb3

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.engines.lockstep import BATCH, pad_rows

    sb3.DQN("MlpPolicy", "LunarLander-v3", device="cpu", learning_starts=0, buffer_size=100,
            exploration_final_eps=0.3).save(tmp_path / "q.zip")
    b = bundled("LunarLander-v3")
    obs = np.concatenate([t.observations for t in load_dataset(b.dataset("frozen"), env_id="LunarLander-v3").trajectories])
    obs = obs[:: max(1, len(obs) // 3000)].astype(np.float32)
    rng = np.random.default_rng(0)
    for agent in (load_agent(b.agent, "LunarLander-v3"), load_agent(tmp_path / "q.zip", "LunarLander-v3")):
        net = greedy_net(agent)
        assert net.epsilon == (0.0 if net.softmax else pytest.approx(0.3))
        for start in range(0, len(obs), BATCH):
            rows = obs[start:start + BATCH]
            u = rng.random(len(rows))
            actions, certain = net.sample(rows, u)
            want = agent.act(pad_rows(rows, BATCH), deterministic=False, noise=pad_rows(u, BATCH))[: len(rows)]
            assert np.array_equal(actions[certain], want[certain])
            assert certain.mean() > 0.95


def test_a_draw_on_a_boundary_is_never_certain():
    net = _net((np.eye(2), np.zeros(2), ""), softmax=True)  # equal logits: probabilities 1/2, 1/2
    obs = np.zeros((3, 2), np.float32)
    actions, certain = net.sample(obs, np.array([0.5, 0.1, 0.9]))
    assert certain.tolist() == [False, True, True] and actions.tolist()[1:] == [0, 1]
