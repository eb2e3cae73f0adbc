"""An agent's action computed in numpy, certified equal to the one torch computes.

The tree engine's copies (:mod:`xrl_core.engines.walker`, no torch) take a tick's actions from this
copy of the acting network. Its outputs need not round as torch's do, so each row carries a bound on
how far torch's float32 evaluation can be from the exact one; where the best action leads the others
by more than that, torch picks it too (the row is *certain*), and the other rows are asked of torch,
as the inline engine computes them. Sampling (:meth:`GreedyNet.sample`) is certified the same way: a
draw far enough from every boundary of the cumulative probabilities falls in torch's action.
Supported: PPO and A2C with a categorical policy, and DQN; a flat observation (with an RL Zoo
VecNormalize normalizer); ``Linear`` layers with ``Tanh`` or ``ReLU`` between them. :func:`greedy_net`
gives None for anything else, and the engine takes the inline route.

The one bound (:meth:`GreedyNet.torch_error`; the copy runs in float64, far below float32's
rounding). Per layer ``z = h W + b`` with ``n`` inputs, torch's input within ``e`` of the exact ``h``
(``e = 0`` for the observation): ``|z_torch - z| <= gamma(n + 1) ((|h| + e) |W| + |b|) + e |W|``,
``gamma(k) = k u / (1 - k u)``, ``u = 2**-24`` (any order of summation, fused multiply-add or not);
a ``tanh`` adds ``ACT_ULPS`` ulps of its output, ``ReLU`` nothing; every layer adds ``UNDERFLOW``
(products below float32's smallest normal lose up to ``2**-150`` each). The best action is certain
where it leads every other by more than both their bounds, and, under softmax (whose float32
probabilities can tie where logits differ by a few ulps), by ``SOFTMAX_ULPS`` ulps of the logits'
scale too (``tests/test_greedy_net.py`` has the derivation). Each term has a test that fails without
it (``tests/test_mutations_caught.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from xrl_core.agents.kinds import DiscreteActorCritic, QNetwork
from xrl_core.foundations.lazy import lazy_import

U = 2.0 ** -24  # float32 unit roundoff
ACT_ULPS = 4.0  # ulps of error allowed to torch's float32 tanh (Sleef's, which it uses, is within 1)
SOFTMAX_ULPS = 64.0  # logit margin, in ulps of the logits' scale, below which float32 softmax may tie
UNDERFLOW = 1e-37  # per layer: far above what n products or tanhs below float32's smallest normal lose (n 2**-150)
FLOAT32_SAFE = 1e37  # a layer whose sums could come nearer float32's largest value (3.4e38) is never certain


def _gamma(n: int) -> float:
    return n * U / (1.0 - n * U)


@dataclass(frozen=True)
class GreedyNet:
    """``layers``: ``(W (in, out) float32, b (out,) float32, activation)`` with activation ``tanh``,
    ``relu`` or ``""``; ``softmax``: the action is the argmax of softmax probabilities (an
    actor-critic) rather than of the outputs (a Q-network)."""

    layers: tuple
    softmax: bool
    normalizer: object = None  # xrl_core.agents.vecnormalize.ObsNormalizer, applied first
    margin: float = 0.0  # an extra logit margin a certain row needs (the tests set it high to ask torch everywhere)
    epsilon: float = 0.05  # a Q-network's exploration rate when sampled (``xrl_core.agents.kinds.QNetwork``)
    _f64: tuple = field(init=False, repr=False, compare=False)
    _by_mag: dict | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Per layer, in float64: W, b, |W|, |b|, gamma(n + 1) (module doc).
        object.__setattr__(self, "_f64", tuple(
            (W.astype(np.float64), b.astype(np.float64), np.abs(W).astype(np.float64),
             np.abs(b).astype(np.float64), _gamma(W.shape[0] + 1)) for W, b, _ in self.layers))
        tanh_between = len(self.layers) > 1 and all(a == "tanh" for *_, a in self.layers[:-1]) and not self.layers[-1][2]
        object.__setattr__(self, "_by_mag", {} if tanh_between else None)

    @property
    def n_actions(self) -> int:
        return int(self.layers[-1][0].shape[1])

    def _forward(self, x: np.ndarray, keep: bool = False):
        """The float64 logits of ``x`` (and, with ``keep``, every layer's input)."""
        h = x.astype(np.float64)
        inputs = [h]
        for (_, _, activation), (W, b, *_) in zip(self.layers, self._f64):
            z = h @ W
            z += b
            if activation == "tanh":
                np.tanh(z, out=z)
            elif activation == "relu":
                np.maximum(z, 0.0, out=z)
            h = z
            if keep:
                inputs.append(h)
        return (inputs.pop(), inputs) if keep else h

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(actions, certain)`` for a batch: the argmax per row (int64), and whether it is certain to
        be torch's (the batch's bound certifies most rows; the others get it element by element)."""
        actions, unsure = self._greedy(obs)
        certain = np.ones(len(actions), dtype=bool)
        if unsure is not None:
            certain[unsure] = False
        return actions, certain

    def tick(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`act` for a tick of the tree engine's copies: the actions, and the rows that are not
        certain (None where every row is: the common case, in the fewest numpy calls)."""
        return self._greedy(obs)

    def _greedy(self, obs):
        x, logits, inputs, err, pair, scale = self._logits_and_error(obs)
        actions = logits.argmax(axis=1)
        if actions.dtype != np.int64:
            actions = actions.astype(np.int64)
        if logits.shape[1] == 1:
            return actions, None
        return actions, self._greedy_unsure(logits, inputs, pair, scale, actions)

    def _logits_and_error(self, obs):
        """The batch's float64 logits and every layer's input, bounds on torch's error for all of them
        (on any one logit, and on the sum of any two logits' errors), and the logits' scale.

        The batch's bound is the one bound (:meth:`torch_error`) of a row that holds, unit by unit, the
        largest |value| of every row: the bound grows with each of them, so it covers every row."""
        x = obs if isinstance(obs, np.ndarray) and obs.dtype == np.float32 else np.asarray(obs, dtype=np.float32)
        if self.normalizer is not None:
            x = self.normalizer(x)
        logits, inputs = self._forward(x, keep=True)
        if not len(x):
            return x, logits, inputs, 0.0, 0.0, 1.0
        # fmax: a NaN row (never certain: its own gap fails every test) must not make every row uncertain.
        if self._by_mag is not None:
            worst = self._tanh_net_bound(float(np.fmax.reduce(np.abs(x), axis=None)))
        else:
            peak = [np.fmax.reduce(np.abs(v), axis=0, keepdims=True) for v in inputs]
            worst = self.torch_error(peak, np.fmax.reduce(np.abs(logits), axis=0, keepdims=True))[0]
        top2 = np.sort(worst)[-2:]
        pair = float(top2.sum()) if len(worst) > 1 else 2.0 * float(worst[0])
        scale = float(np.fmax.reduce(np.abs(logits), axis=None)) + 1.0
        return x, logits, inputs, float(worst.max()), pair, scale

    def _tanh_net_bound(self, mag0: float) -> np.ndarray:
        """The same bound where a tanh is between every two layers: at |observation| ``mag0`` rounded up
        to the next 2**(k/8) and every later input at its largest, 1; kept per k (the tree engine's
        copies ask it every tick)."""
        if not mag0 < FLOAT32_SAFE:
            return np.full(self.n_actions, np.inf)
        k = math.ceil(8 * math.log2(mag0)) if mag0 > 0 else None
        if k not in self._by_mag:
            m = 0.0 if k is None else max(2.0 ** (k / 8), mag0)
            peak = [np.full((1, W.shape[0]), 1.0 if i else m) for i, (W, _, _) in enumerate(self.layers)]
            self._by_mag[k] = self.torch_error(peak, np.ones((1, self.n_actions)))[0]
        return self._by_mag[k]

    def _greedy_unsure(self, logits, inputs, pair, scale, actions) -> np.ndarray | None:
        """The rows where torch's argmax may not be ``actions`` (None: none), certain where the best
        logit leads the next by more than ``pair`` (a bound on two logits' errors together), or else
        by the element-wise bound (:meth:`_bound`)."""
        two = np.sort(logits, axis=1)
        soft = SOFTMAX_ULPS * 2.0 * U * (scale + math.log(logits.shape[1])) if self.softmax else 0.0
        margin = soft + 1e-12 * scale + self.margin  # 1e-12: the float64 evaluation's own rounding, many times over
        gap = two[:, -1] - two[:, -2]
        need = pair + margin
        if gap.min(initial=np.inf) > need:  # NaN fails this test, and every one below
            return None
        doubt = np.flatnonzero(~(gap > need))
        unsure = doubt[~self._bound([v[doubt] for v in inputs], logits[doubt], actions[doubt], margin)]
        return unsure if len(unsure) else None

    def sample(self, obs: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(actions, certain)`` sampled with one uniform ``u`` per row, as the agent samples
        (:mod:`xrl_core.agents.kinds`): an actor-critic by inverting the CDF of its float32
        probabilities, a Q-network epsilon-greedy. Certain where the agent's own draw cannot differ.

        A probability torch computes is within a relative ``rho`` of the exact one, ``rho = exp(2 e)
        - 1`` from the logits' error ``e`` plus ``12 u S + (K + 5) u`` from float32's softmax (``S``
        the logits' scale, ``K`` the actions); its normalized cumulative sums are then within
        ``2 rho / (1 - rho)`` of theirs, relatively, so a draw farther than that from every boundary
        falls in the same action."""
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        x, logits, inputs, err, pair, scale = self._logits_and_error(obs)
        k = logits.shape[1]
        if not self.softmax:
            greedy = logits.argmax(axis=1).astype(np.int64, copy=False)
            explore = u < self.epsilon
            random_action = np.minimum((u / max(self.epsilon, 1e-12) * k).astype(np.int64), k - 1)
            certain = np.ones(len(u), dtype=bool)  # an exploring row's action does not depend on the network
            if not explore.all():
                rest = np.flatnonzero(~explore)
                unsure = self._greedy_unsure(logits[rest], [v[rest] for v in inputs], pair, scale, greedy[rest])
                if unsure is not None:
                    certain[rest[unsure]] = False
            return np.where(explore, random_action, greedy), certain
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        cum = np.cumsum(p / p.sum(axis=1, keepdims=True), axis=1)
        actions = np.minimum((u[:, None] > cum).sum(axis=1), k - 1).astype(np.int64)
        softmax_rounding = (12.0 * U * (scale + np.log(k)) + (k + 5) * U)
        rho = np.expm1(2.0 * err) + softmax_rounding
        certain = self._draw_clear(u, cum, rho) if np.isfinite(rho) else np.zeros(len(u), dtype=bool)
        if not certain.all():
            doubt = np.flatnonzero(~certain)
            row_err = self.torch_error([v[doubt] for v in inputs], logits[doubt]).max(axis=1)
            certain[doubt] = self._draw_clear(u[doubt], cum[doubt], np.expm1(2.0 * row_err) + softmax_rounding)
        return actions, certain

    def _draw_clear(self, u: np.ndarray, cum: np.ndarray, rho) -> np.ndarray:
        """Whether each draw is farther from every boundary but the last than its cumulative sums can move."""
        rho = np.broadcast_to(np.asarray(rho, dtype=np.float64), (len(u),)).reshape(-1, 1)
        inner = cum[:, :-1]  # the last boundary (1) only ever gives the last action
        need = inner * (2.0 * rho / np.maximum(1.0 - rho, 1e-300)) * 1.01 + 1e-12 + self.margin
        return (np.abs(u[:, None] - inner) > need).all(axis=1) & (rho[:, 0] < 0.5)

    def torch_error(self, inputs: list, logits: np.ndarray) -> np.ndarray:
        """A bound on ``|torch's logits - logits|``, element by element, from the float64 inputs of
        every layer and the float64 logits (module doc).

        In place: written for a tick's few rows in doubt, where each numpy call costs more than its arithmetic."""
        err = None  # the observation is exact
        for (_, _, activation), (_, _, absW, b_abs, gamma), h, out in zip(
                self.layers, self._f64, inputs, inputs[1:] + [logits]):
            # The terms: the summation's rounding of the exact inputs, gamma (|h| |W| + |b|); the input's
            # error carried through W, err |W|, and rounded with the rest, (1 + gamma) err |W| (together
            # gamma ((|h| + err) |W| + |b|) + err |W|, the module doc's bound).
            peak = np.abs(h) @ absW
            peak += b_abs
            new = peak * gamma
            if err is not None:
                carried = err @ absW
                peak += carried  # the largest |sum| torch can form
                new += carried * (1.0 + gamma)
            if not peak.max(initial=0.0) < FLOAT32_SAFE:  # torch's would overflow where this does not
                new[~(peak < FLOAT32_SAFE)] = np.inf
            if activation == "tanh":  # ACT_ULPS ulps of its output, |out| + new at most
                t = np.abs(out)
                t += new
                t *= ACT_ULPS * 2.0 * U
                new += t
            new += UNDERFLOW
            err = new
        err *= 1.0 + 1e-6  # and the float64 evaluation's own rounding, many times over
        return err

    def _bound(self, inputs: list, logits: np.ndarray, actions: np.ndarray, margin: float) -> np.ndarray:
        """Whether torch's argmax is ``actions``, bounding its error element by element."""
        err = self.torch_error(inputs, logits)
        rows = np.arange(len(logits))
        need = err[rows, actions][:, None] + err + margin
        clear = (logits[rows, actions][:, None] - logits) > need
        clear[rows, actions] = True
        return clear.all(axis=1)


def _layers(modules) -> tuple | None:
    """``Linear`` layers, each followed by at most one ``Tanh`` or ``ReLU`` (those very classes, not
    subclasses that may compute otherwise), in float32; None for anything else."""
    torch = lazy_import("torch")
    nn = lazy_import("torch.nn")

    out: list = []
    for m in modules:
        if type(m) is nn.Linear:
            if m.weight.dtype != torch.float32 or (m.bias is not None and m.bias.dtype != torch.float32):
                return None
            W = m.weight.detach().cpu().numpy().T.copy()
            b = m.bias.detach().cpu().numpy().copy() if m.bias is not None else np.zeros(W.shape[1], np.float32)
            out.append([W, b, ""])
        elif type(m) in (nn.Tanh, nn.ReLU) and out and not out[-1][2]:
            out[-1][2] = "tanh" if type(m) is nn.Tanh else "relu"
        else:
            return None
    return tuple(tuple(layer) for layer in out) if out else None


def torch_is_ieee() -> bool:
    """Whether torch's float32 matrix products on the CPU are plain IEEE float32, as the bound assumes.

    ``torch.set_float32_matmul_precision("medium")`` (or oneDNN's fp32 precision set to bf16 or tf32)
    lets a CPU with bf16 units compute Linear layers in bfloat16, whose error is far beyond the
    bound; then the tree engine is not used (checked when the engine is chosen, which builds the copy)."""
    torch = lazy_import("torch")

    if torch.get_float32_matmul_precision() != "highest":
        return False
    for backend in (getattr(torch.backends, "mkldnn", None), torch.backends):
        precision = getattr(getattr(backend, "matmul", None), "fp32_precision", None) if backend is not None else None
        if precision not in (None, "none", "ieee"):
            return False
    return True


def greedy_net(agent) -> GreedyNet | None:
    """The numpy copy of ``agent``'s greedy policy, or None where it is not supported (module doc):
    exactly SB3's own classes (a subclass may compute otherwise), on the CPU, with torch in IEEE
    float32; anything unexpected gives None, so the caller takes the inline route."""
    try:
        return _greedy_net(agent)
    except Exception:  # noqa: BLE001  (an agent of an unexpected shape: not copyable, not an error)
        return None


def _greedy_net(agent) -> GreedyNet | None:
    FlattenExtractor = lazy_import("stable_baselines3.common.torch_layers").FlattenExtractor
    MlpExtractor = lazy_import("stable_baselines3.common.torch_layers").MlpExtractor
    SB3QNetwork = lazy_import("stable_baselines3.dqn.policies").QNetwork

    space, actions = agent.model.observation_space, agent.model.action_space
    if (type(space) is not gym.spaces.Box or len(space.shape) != 1 or type(actions) is not gym.spaces.Discrete
            or agent.spec.is_continuous or not torch_is_ieee()):
        return None
    policy = agent.model.policy
    if str(policy.device) != "cpu":
        return None
    kind = agent.kind
    if type(kind) is DiscreteActorCritic:
        if type(policy.mlp_extractor) is not MlpExtractor:  # forward_actor is what the agent calls
            return None
        extractor = policy.pi_features_extractor
        modules = list(policy.mlp_extractor.policy_net) + [policy.action_net]
        softmax, epsilon = True, 0.0
    elif type(kind) is QNetwork:
        q = agent.model.q_net
        if type(q) is not SB3QNetwork:
            return None
        extractor, modules, softmax = q.features_extractor, list(q.q_net), False
        epsilon = float(getattr(agent.model, "exploration_final_eps", 0.05))
    else:
        return None
    if type(extractor) is not FlattenExtractor:
        return None
    layers = _layers(modules)
    if layers is None or layers[0][0].shape[0] != space.shape[0] or layers[-1][0].shape[1] != agent.spec.n_actions:
        return None
    return GreedyNet(layers, softmax, agent.normalizer, epsilon=epsilon)
