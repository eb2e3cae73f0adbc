"""Mutations the suite missed (issue 28), each now caught by a known answer."""

from __future__ import annotations

import shutil
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from xrl_core.explain import fidelity as fid
from xrl_core.data.assets import bundled
from xrl_core.envs.spec import get_env_spec


def test_a_random_window_lands_on_every_position_the_last_one_too():
    rng = np.random.default_rng(0)
    starts = [fid.random_window(7, 3, rng)[0] for _ in range(2000)]
    counts = np.bincount(starts, minlength=5)
    assert len(counts) == 5 and counts.min() > 300  # positions 0..4 (4 = the last), about 400 each
    assert max(fid.random_window(3, 3, rng) for _ in range(5)) == (0, 2)  # a window as long as the episode


def test_a_checkpoint_weight_changed_under_its_checksum_is_refused(tmp_path):
    """Finite, right shape and dtype, one weight nudged: only the checksum can tell, and it must."""
    from xrl_core.agents.checkpoints import CheckpointError, open_checkpoints

    source = bundled("Acrobot-v1").folder / "checkpoints.npz"
    target = tmp_path / "checkpoints.npz"
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        names = zin.namelist()
        victim = next(n for n in names if n.startswith("c") and n.endswith(".npy"))
        for name in names:
            data = zin.read(name)
            if name == victim:
                import io

                arr = np.load(io.BytesIO(data), allow_pickle=False)
                arr = arr.copy()
                arr.flat[0] = np.nextafter(arr.flat[0], np.float32(np.inf))
                buf = io.BytesIO()
                np.save(buf, arr, allow_pickle=False)
                data = buf.getvalue()
            zout.writestr(name, data)
    open_checkpoints(source, "Acrobot-v1")  # the original opens
    with pytest.raises(CheckpointError, match="does not match its checksum"):
        open_checkpoints(target, "Acrobot-v1")
    shutil.rmtree(tmp_path, ignore_errors=True)


def _verdict(n: int, better: int, worse: int) -> str:
    from xrl_core.counterfactuals.records import verdict

    comps = [{"step": 3, "action_index": i, "action_name": f"a{i}", "compared": c, "rule": "near-tie",
              "return_change": {"better": 5.0, "worse": -5.0, "equal": 0.0}[c], "mean_return": 0.0,
              "null_return": 0.0, "samples": 1, "low": None, "high": None}
             for i, c in enumerate(["better"] * better + ["worse"] * worse + ["equal"] * (n - better - worse))]
    summary = {"total": n, "better": better, "worse": worse, "equal": n - better - worse, "rule": "near-tie",
               "samples": 1}
    result = SimpleNamespace(summary=summary, comparisons=comps, played_by={}, config={}, branch_steps=[],
                             original={"return": 0.0}, nulls=[])
    return verdict(result, get_env_spec("LunarLander-v3"))


@pytest.mark.parametrize("n,better,closer_look", [(4, 1, False), (3, 1, True), (20, 5, False), (20, 6, True)])
def test_the_closer_look_sentence_starts_above_a_quarter_better(n, better, closer_look):
    """"deserve a closer look" where more than a quarter of the alternatives did better: at exactly a
    quarter not, just above it yes (a threshold moved either way fails one case)."""
    text = _verdict(n, better, 0)
    assert ("deserve a closer look" in text) is closer_look, text


# The numpy copy's error bound (xrl_core.engines.numpy_policy): each term must be needed by some row torch computes.

def _one_input_net(w, b, activation: str):
    """One ``Linear(1, 1)`` layer, then ``activation``: as a GreedyNet and as torch computes it."""
    import torch

    from xrl_core.engines.numpy_policy import GreedyNet

    net = GreedyNet(((np.array([[w]], np.float32), np.array([b], np.float32), activation),), softmax=True)
    lin = torch.nn.Linear(1, 1)
    with torch.no_grad():
        lin.weight.fill_(float(w))
        lin.bias.fill_(float(b))

    def torch_out(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = lin(torch.from_numpy(obs))
            return {"tanh": torch.tanh, "relu": torch.relu, "": lambda v: v}[activation](z).numpy()

    return net, torch_out


def _bound_and_error(net, torch_out, obs):
    """The element-wise bound the copy reports, its batch bound, and torch's actual error, per row."""
    logits, inputs = net._forward(obs, keep=True)
    return net.torch_error(inputs, logits)[:, 0], net._logits_and_error(obs)[3], np.abs(torch_out(obs) - logits)[:, 0]


def test_the_bound_covers_torchs_tanh_where_its_sums_use_their_whole_allowance():
    """Rows where torch's float32 sum errs by its whole allowance ``gamma(2) (|x w| + |b|)`` and its
    tanh rounds further the same way: only the tanh allowance (``ACT_ULPS``) covers the rest.

    With exact products the summation allowance is spare and hides a missing tanh allowance (torch's
    tanh is within about half an ulp); so here ``x * w`` rounds down by nearly half an ulp and the
    bias, just under half an ulp, is lost in the sum. z is near 1/16, where tanh(z) ~ z and
    torch's rounding of tanh(z) adds to the sum's error. On about 40 % of these rows the bound
    without its tanh term is below torch's error."""
    k = -4
    w, b = np.float32(1 + 2 ** -12), np.float32((2 ** 24 - 1) * 2.0 ** (k - 48))  # b: just under half an ulp of 2**k
    x = (2.0 ** k + np.arange(2 ** 13) * 2.0 ** (k - 23)).astype(np.float32)  # every float32 in [2**k, 2**k (1 + 2**-10))
    product = x.astype(np.float64) * np.float64(w)  # exact in float64
    rounded = product.astype(np.float32)
    obs = x[product - rounded > 0.49 * np.spacing(rounded)][:, None]
    assert len(obs) > 50

    linear, torch_sum = _one_input_net(w, b, "")
    element, batch, actual = _bound_and_error(linear, torch_sum, obs)
    assert np.all(actual <= element) and np.all(actual <= batch)  # the summation allowance holds...
    if not np.all(actual > 0.97 * element):  # ...and these rows use it whole, as torch 2.13's CPU Linear does
        pytest.skip("torch's float32 Linear here does not round x*w and then +b (a fused multiply-add?): "
                    "these rows do not reach the summation allowance")
    net, torch_tanh = _one_input_net(w, b, "tanh")
    element, batch, actual = _bound_and_error(net, torch_tanh, obs)
    assert np.all(actual <= element) and np.all(actual <= batch)


def test_the_tanh_allowance_alone_covers_torchs_tanh():
    """The bound's tanh term (a tanh layer's bound less the same layer's without it) must cover
    torch's float32 tanh on its own, at every float32 z from 2**-20 to 16 and their negatives:
    the summation allowance beside it can be spent whole by torch's sums (the test above)."""
    z = np.geomspace(2.0 ** -20, 16.0, 30001).astype(np.float32)
    z = np.concatenate([z, -z])[:, None]
    with_tanh, torch_tanh = _one_input_net(1.0, 0.0, "tanh")  # z * 1 + 0: torch's sum is exact
    without, _ = _one_input_net(1.0, 0.0, "")
    term = _bound_and_error(with_tanh, torch_tanh, z)[0] - _bound_and_error(without, lambda v: v, z)[0]
    tanh_error = np.abs(torch_tanh(z) - np.tanh(z.astype(np.float64)))[:, 0]
    assert np.all(term >= tanh_error) and tanh_error.max() > 0


@pytest.mark.parametrize("activation", ["tanh", "relu", ""])
def test_the_bound_covers_products_that_underflow(activation):
    """A product below float32's smallest normal (1.2e-38) is rounded to a multiple of 2**-149 and
    loses up to 2**-150, which no relative allowance covers: the bound's absolute one must."""
    net, torch_out = _one_input_net(np.float32(3e-20), 0.0, activation)
    obs = np.linspace(1e-20, 2e-20, 4096, dtype=np.float32)[:, None]  # products of 3e-40 to 6e-40
    element, batch, actual = _bound_and_error(net, torch_out, obs)
    assert actual.max() > 0 and np.all(actual <= element) and np.all(actual <= batch)


@pytest.mark.parametrize("activation", ["", "relu"])  # one bound per logit (linear), one per batch (relu)
def test_the_bound_covers_a_sum_rounded_at_the_bias(activation):
    """x * 1 is exact, x + 1 rounds by up to half an ulp of 1: an error the bias's share of the
    summation allowance (``gamma(2) |b|``) covers and nothing else does (no tanh after it)."""
    net, torch_out = _one_input_net(1.0, 1.0, activation)
    obs = np.linspace(1e-4, 1e-3, 4096, dtype=np.float32)[:, None]
    element, batch, actual = _bound_and_error(net, torch_out, obs)
    assert actual.max() > 2 ** -26 and np.all(actual <= element) and np.all(actual <= batch)


def test_the_bound_carries_a_layers_error_into_the_next():
    """Two layers of one unit: the first errs by its whole allowance (the rows of the tanh test above,
    a ReLU instead of the tanh), the second adds its own rounding (``h * 1 + b2``, ``b2`` lost). The
    first layer's error must pass into the second's bound (``err |W|``): the second layer's own
    allowance, ``gamma(2) (|h| + |b2|)``, is about two thirds of what torch's logit is off by."""
    import torch

    from xrl_core.engines.numpy_policy import GreedyNet

    k = -4
    w, b = np.float32(1 + 2 ** -12), np.float32((2 ** 24 - 1) * 2.0 ** (k - 48))
    x = (2.0 ** k + np.arange(2 ** 13) * 2.0 ** (k - 23)).astype(np.float32)
    product = x.astype(np.float64) * np.float64(w)
    rounded = product.astype(np.float32)
    obs = x[product - rounded > 0.49 * np.spacing(rounded)][:, None]
    layers = ((np.array([[w]], np.float32), np.array([b], np.float32), "relu"),
              (np.array([[1.0]], np.float32), np.array([b], np.float32), ""))
    net = GreedyNet(layers, softmax=True)
    model = torch.nn.Sequential(torch.nn.Linear(1, 1), torch.nn.ReLU(), torch.nn.Linear(1, 1))
    with torch.no_grad():
        for lin, (W, bias, _) in zip((model[0], model[2]), layers):
            lin.weight.fill_(float(W[0, 0]))
            lin.bias.fill_(float(bias[0]))
        got = model(torch.from_numpy(obs)).numpy()[:, 0]
    logits, inputs = net._forward(obs, keep=True)
    actual = np.abs(got - logits[:, 0])
    own = 2 * 2.0 ** -24 * (np.abs(inputs[1][:, 0]) + b)  # the second layer's own allowance
    if not np.all(actual > 1.4 * own):  # torch 2.13's CPU Linear rounds x*w, then +b
        pytest.skip("torch's float32 Linear here does not round x*w and then +b: these rows do not reach the allowance")
    assert np.all(actual <= net.torch_error(inputs, logits)[:, 0]) and np.all(actual <= net._logits_and_error(obs)[3])


def test_a_lead_torchs_two_roundings_can_close_is_never_certain():
    """Two logits of one input, ``1.5 x - d`` and ``(1.5 + 2**-23) x + d`` (``d`` just under half an
    ulp): the second is larger, by about 0.78 of the two logits' error bounds together, yet torch
    rounds the first product up and the second down, loses both biases and ties them, and its
    argmax takes the first. Such a row is certain only if its lead is held against both logits'
    errors (``pair``, and ``err[action] + err[j]`` row by row), not one."""
    import torch

    from xrl_core.engines.numpy_policy import GreedyNet

    k = -4
    w = np.array([[1.5, np.nextafter(np.float32(1.5), np.float32(2))]], np.float32)
    d = np.float32((2 ** 24 - 1) * 2.0 ** (k - 47))  # just under half an ulp of the products (about 2.25 * 2**k)
    b = np.array([-d, d], np.float32)
    obs = (1.5 * 2.0 ** k + np.arange(2 ** 13) * 2.0 ** (k - 23)).astype(np.float32)[:, None]
    lin = torch.nn.Linear(1, 2)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(w.T.copy()))
        lin.bias.copy_(torch.from_numpy(b))
        torch_actions = lin(torch.from_numpy(obs)).argmax(dim=1).numpy()  # as a Q-network agent acts
    net = GreedyNet(((w, b, ""),), softmax=False)
    actions, certain = net.act(obs)
    assert (actions != torch_actions).sum() > 500  # rows where the copy and torch disagree exist...
    assert np.array_equal(actions[certain], torch_actions[certain])  # ...and none of them is certain


def _agent_draws(logits_t, u: np.ndarray) -> np.ndarray:
    """An actor-critic's sampled actions from torch's float32 logits, as xrl_core.agents.kinds draws them."""
    import torch

    probs = torch.softmax(logits_t - logits_t.logsumexp(dim=-1, keepdim=True), dim=-1).numpy().astype(np.float64)
    cum = np.cumsum(probs / probs.sum(axis=1, keepdims=True), axis=1)
    return np.minimum((u[:, None] > cum).sum(axis=1), probs.shape[1] - 1)


@pytest.mark.parametrize("case", ["softmax rounding", "logit error", "huge logit error"])
def test_a_draw_between_torchs_boundary_and_the_copys_is_never_certain(case):
    """Each row's uniform draw is put halfway between where the copy's cumulative probability and the
    agent's (torch's float32) fall, so the two draw different actions: no such row may be certain.
    What moves torch's boundary: only float32's softmax (exact logits near 0: the allowance
    ``12 u S + (K + 5) u``), the logits' error (sums of products near 1000 that cancel: the
    ``exp(2 e) - 1`` term), or a logit error so large that no draw is safe (near 1e7, where the
    bound on the probabilities' relative error exceeds 1)."""
    import torch

    from xrl_core.engines.numpy_policy import GreedyNet

    rng = np.random.default_rng(0)
    if case == "softmax rounding":
        w = np.eye(2, dtype=np.float32)  # logits = the observation, exactly
        obs = rng.uniform(-1e-3, 1e-3, (4096, 2)).astype(np.float32)
    else:  # logit 0 = (x1 - x2) w, logit 1 = 0: both products round, their difference does not
        big, offset = (1e3, rng.uniform(-3.0, 0.0, 4096)) if case == "logit error" else (1e7, -4.0)
        w = np.array([[1 + 2 ** -12, 0.0], [-(1 + 2 ** -12), 0.0]], np.float32)
        x2 = (big * (1 + rng.uniform(0, 0.5, 4096))).astype(np.float32)
        obs = np.stack([(x2 + offset).astype(np.float32), x2], axis=1)
    b = np.zeros(2, np.float32)
    net = GreedyNet(((w, b, ""),), softmax=True)
    lin = torch.nn.Linear(2, 2)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(w.T.copy()))
        lin.bias.zero_()
        logits_t = lin(torch.from_numpy(obs))
    exact = obs.astype(np.float64) @ w.astype(np.float64)
    p_exact = 1.0 / (1.0 + np.exp(exact[:, 1] - exact[:, 0]))  # the copy's first boundary
    p_torch = torch.softmax(logits_t - logits_t.logsumexp(dim=-1, keepdim=True), dim=-1).numpy().astype(np.float64)
    p_torch = p_torch[:, 0] / p_torch.sum(axis=1)
    u = (p_exact + p_torch) / 2
    actions, certain = net.sample(obs, u)
    agent = _agent_draws(logits_t, u)
    assert (actions != agent).sum() > 100  # rows where the copy and the agent draw differently exist...
    assert np.array_equal(actions[certain], agent[certain])  # ...and none of them is certain
