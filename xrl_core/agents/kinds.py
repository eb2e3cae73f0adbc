"""One implementation per kind of SB3 agent, picked once when an :class:`~xrl_core.agents.agent.Agent` is made.

Like SB3's ``make_proba_distribution``, the choice of how to act, what V, pi and Q are, is made
from the algorithm and the action space at construction; no call re-branches on them:

==========================  ============  ===========================================================
kind                        algorithms    V(o), pi(.|o), Q(o, .)
==========================  ============  ===========================================================
``DiscreteActorCritic``     PPO, A2C      the critic; the categorical policy; no Q
``GaussianActorCritic``     PPO, A2C      the critic; the Gaussian's density at the grid points; no Q
``QNetwork``                DQN           max_a Q; one-hot greedy policy; the Q-network
``SquashedGaussianActorQ``  SAC           max over the grid of Q; the squashed Gaussian's density at
                                          the grid points; min over the twin critics at the grid points
``DeterministicActorQ``     TD3           max over the grid of Q; one-hot at the grid point nearest
                                          the actor's action; the first critic at the grid points
==========================  ============  ===========================================================

Every method takes a tensor of (already normalized) observations, shape (N, d), and returns numpy
arrays: float32 for acting, float64 for V, pi and Q, which :class:`~xrl_core.agents.agent.Agent` asks of
the same kind made over a float64 copy of the model (the agents module doc says why); rows are independent of each other, so a batch padded to a fixed size
gives the same rows as the batch alone (the rollout engine relies on it for bit-identity).

Which Q for SAC and TD3: the critic each actor is trained to maximize. SB3's SAC actor loss uses
the minimum over all its critics (``min_qf_pi``), so SAC's Q is that minimum; SB3's TD3 actor
loss uses ``critic.q1_forward`` (the first critic alone), so TD3's Q is the first critic. The
critics take actions scaled to [-1, 1] (``policy.scale_action``), as the replay buffer stores them.

V for SAC and TD3 is max over the grid points of Q, as V = max_a Q for a DQN: the grid is the one
set of actions the metrics compare (METHOD.md, "Continuous actions"). The actor's own action may
score above every grid point; V is still read off the grid, so that dQ, v_norm and the tabular
targets all refer to the same actions.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from xrl_core.envs.spec import EnvSpec
from xrl_core.foundations.errors import UnsupportedSpaceError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.registry import Registry

# Grid evaluations of a critic: at most this many (observation, action) rows per forward pass.
CRITIC_ROWS = 16384


class AgentKind:
    """What one kind of agent answers; subclasses fill in every method they support."""

    name: ClassVar[str]
    #: the agent has its own Q(o, a), read by the ``native`` Q-estimator
    has_q: ClassVar[bool] = False

    def __init__(self, model, spec: EnvSpec, algorithm: str) -> None:
        self.model = model
        self.policy = model.policy
        self.spec = spec
        self.algorithm = algorithm

    def act(self, obs_t, deterministic: bool, rng: np.random.Generator | None, noise) -> np.ndarray:
        raise NotImplementedError

    def values(self, obs_t) -> np.ndarray:
        raise NotImplementedError

    def action_probs(self, obs_t) -> np.ndarray:
        raise NotImplementedError

    def q_values(self, obs_t) -> np.ndarray:
        raise UnsupportedSpaceError(
            f"the {self.algorithm} agent has no Q-network; use the 'tabular' or 'lookahead' Q-estimator"
        )


def _uniforms(noise, rng: np.random.Generator | None, n: int) -> np.ndarray:
    if noise is None:
        noise = (rng or np.random.default_rng()).random(n)
    return np.asarray(noise, dtype=np.float64).reshape(-1)


def _normals(noise, rng: np.random.Generator | None, shape: tuple) -> np.ndarray:
    if noise is None:
        noise = (rng or np.random.default_rng()).standard_normal(shape)
    return np.asarray(noise).reshape(shape)


def _one_hot(index: np.ndarray, k: int) -> np.ndarray:
    out = np.zeros((len(index), k), dtype=np.float64)
    out[np.arange(len(index)), index] = 1.0
    return out


def _normalized_density(logp: np.ndarray) -> np.ndarray:
    logp = logp - logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    return p / p.sum(axis=1, keepdims=True)


# -- actor-critic: PPO, A2C --------------------------------------------------------------------
class DiscreteActorCritic(AgentKind):
    """A categorical policy and a state-value critic. Sampling: one uniform per row, inverse CDF."""

    name = "discrete actor-critic"

    def act(self, obs_t, deterministic, rng, noise):
        if deterministic:  # argmax of the float32 probabilities: the float64 copy would not change it
            return self._probs(obs_t).cpu().numpy().argmax(axis=1).astype(np.int64)
        probs = self.action_probs(obs_t)
        u = _uniforms(noise, rng, len(probs)).reshape(-1, 1)
        cum = np.cumsum(probs / probs.sum(axis=1, keepdims=True), axis=1)
        return np.minimum((u > cum).sum(axis=1), probs.shape[1] - 1).astype(np.int64)

    def values(self, obs_t):
        return self.policy.predict_values(obs_t).flatten().cpu().numpy().astype(np.float64)

    def action_probs(self, obs_t):
        return self._probs(obs_t).cpu().numpy().astype(np.float64)

    def _latent_pi(self, obs_t):
        """The actor's latent, as SB3's ``get_distribution`` computes it."""
        BaseModel = lazy_import("stable_baselines3.common.policies").BaseModel

        p = self.policy  # SB3 calls BaseModel's extract_features (``super()``), not the policy's override
        return p.mlp_extractor.forward_actor(BaseModel.extract_features(p, obs_t, p.pi_features_extractor))

    def _probs(self, obs_t):
        """pi(.|o) as float32, the very operations of SB3's ``get_distribution(obs).distribution.probs``
        (``Categorical(logits=...)`` normalizes the logits by their logsumexp, then takes the softmax),
        without building the distribution objects: the rollout engine asks once a tick, and those
        objects cost more than the network. ``tests/test_agent_kinds.py`` checks the bits against SB3's."""
        torch = lazy_import("torch")

        logits = self.policy.action_net(self._latent_pi(obs_t))
        return torch.softmax(logits - logits.logsumexp(dim=-1, keepdim=True), dim=-1)


class GaussianActorCritic(DiscreteActorCritic):
    """A diagonal Gaussian policy (actions clipped to the bounds) and a state-value critic.

    Deterministic: the mean. Sampled: mean + std * noise (standard normals, shape (N, dim)).
    pi over the grid: the Gaussian's density at the grid points, normalized (METHOD.md).
    """

    name = "continuous actor-critic"

    def act(self, obs_t, deterministic, rng, noise):
        if deterministic:  # the Gaussian's mean is the action net's output (SB3's ``proba_distribution``)
            actions = self.policy.action_net(self._latent_pi(obs_t)).cpu().numpy()
        else:
            dist = self.policy.get_distribution(obs_t).distribution
            mean = dist.mean.cpu().numpy()
            actions = mean + dist.stddev.cpu().numpy() * _normals(noise, rng, mean.shape)
        space = self.model.action_space
        return np.clip(actions, space.low, space.high).astype(np.float32)

    def action_probs(self, obs_t):
        torch = lazy_import("torch")

        dist = self.policy.get_distribution(obs_t)
        grid = torch.as_tensor(self.spec.action_grid, device=obs_t.device, dtype=obs_t.dtype)
        n = obs_t.shape[0]
        logp = np.stack([dist.log_prob(grid[k].expand(n, -1)).cpu().numpy().astype(np.float64)
                         for k in range(grid.shape[0])], axis=1)
        return _normalized_density(logp)


# -- Q-network: DQN -----------------------------------------------------------------------------
class QNetwork(AgentKind):
    """A DQN: greedy on its Q-network; sampled epsilon-greedy with its final exploration rate.

    One uniform per row decides both whether to explore and which action to take. V = max_a Q;
    pi is the greedy policy, one-hot.
    """

    name = "Q-network"
    has_q = True

    def _q(self, obs_t) -> np.ndarray:
        return self.model.q_net(obs_t).cpu().numpy()

    def act(self, obs_t, deterministic, rng, noise):
        q = self._q(obs_t)
        actions = q.argmax(axis=1)
        if not deterministic:
            u = _uniforms(noise, rng, len(actions))
            eps = float(getattr(self.model, "exploration_final_eps", 0.05))
            random_action = np.minimum((u / max(eps, 1e-12) * q.shape[1]).astype(np.int64), q.shape[1] - 1)
            actions = np.where(u < eps, random_action, actions)
        return actions.astype(np.int64)

    def values(self, obs_t):
        return self.model.q_net(obs_t).max(dim=1).values.cpu().numpy().astype(np.float64)

    def action_probs(self, obs_t):
        return _one_hot(self._q(obs_t).argmax(axis=1), self.spec.n_actions)

    def q_values(self, obs_t):
        return self._q(obs_t).astype(np.float64)


# -- actor + Q critic: SAC, TD3 -------------------------------------------------------------------
class ActorQ(AgentKind):
    """A continuous actor with a Q(o, a) critic (SB3's off-policy ``policy.actor``, ``policy.critic``).

    The actor acts in [-1, 1] (tanh); ``policy.unscale_action`` maps it to the env's bounds, as
    SB3's ``predict`` does. Q is evaluated at the grid points; V is max over them (module doc).
    """

    has_q = True

    def __init__(self, model, spec: EnvSpec, algorithm: str) -> None:
        super().__init__(model, spec, algorithm)
        self.actor, self.critic = self.policy.actor, self.policy.critic
        grid = np.asarray(spec.action_grid, dtype=np.float32)
        self.scaled_grid = np.clip(self.policy.scale_action(grid), -1.0, 1.0).astype(np.float32)

    def _to_env(self, scaled) -> np.ndarray:
        space = self.model.action_space
        actions = self.policy.unscale_action(scaled.cpu().numpy())
        return np.clip(actions, space.low, space.high).astype(np.float32)

    def _critic(self, obs_rows, act_rows):
        """Q of each (observation, scaled action) row, shape (rows,)."""
        raise NotImplementedError

    def q_values(self, obs_t):
        torch = lazy_import("torch")

        n, k = obs_t.shape[0], self.scaled_grid.shape[0]
        grid = torch.as_tensor(self.scaled_grid, device=obs_t.device, dtype=obs_t.dtype)
        per = max(1, CRITIC_ROWS // k)
        out = []
        for i in range(0, n, per):
            chunk = obs_t[i:i + per]
            m = chunk.shape[0]
            rows = self._critic(chunk.repeat_interleave(k, dim=0), grid.repeat(m, 1))
            out.append(rows.reshape(m, k).cpu().numpy().astype(np.float64))
        return np.concatenate(out) if out else np.zeros((0, k))

    def values(self, obs_t):
        return self.q_values(obs_t).max(axis=1)


class SquashedGaussianActorQ(ActorQ):
    """SAC: a tanh-squashed Gaussian actor and twin critics (Q = their minimum, as SAC's actor loss).

    Deterministic: tanh(mean). Sampled: tanh(mean + std * noise), noise standard normals of shape
    (N, dim), exactly SB3's reparametrized sample with the noise given. With gSDE the per-step
    Gaussian (mean, std of SB3's distribution given the features) is sampled the same way.
    pi over the grid: the squashed Gaussian's density (SB3's ``log_prob``, which evaluates a grid
    point on the bounds just inside them) at the scaled grid points, normalized.
    """

    name = "squashed-Gaussian actor + Q critic"

    def _dist(self, obs_t):
        mean, log_std, kwargs = self.actor.get_action_dist_params(obs_t)
        return self.actor.action_dist.proba_distribution(mean, log_std, **kwargs)

    def act(self, obs_t, deterministic, rng, noise):
        torch = lazy_import("torch")

        if deterministic:
            return self._to_env(self.actor(obs_t, deterministic=True))
        normal = self._dist(obs_t).distribution
        eps = torch.as_tensor(_normals(noise, rng, tuple(normal.mean.shape)), dtype=normal.mean.dtype,
                              device=obs_t.device)
        return self._to_env(torch.tanh(normal.mean + normal.stddev * eps))

    def action_probs(self, obs_t):
        torch = lazy_import("torch")

        dist = self._dist(obs_t)
        n = obs_t.shape[0]
        # SB3 takes a point on the bounds float32's eps inside them (TanhBijector.inverse, eps of the
        # dtype); clamped here first, a float64 evaluation reads the density at that same point.
        inside = 1.0 - float(np.finfo(np.float32).eps)
        grid = torch.as_tensor(self.scaled_grid, device=obs_t.device, dtype=obs_t.dtype).clamp(-inside, inside)
        logp = np.stack([dist.log_prob(grid[k].expand(n, -1)).cpu().numpy().astype(np.float64)
                         for k in range(grid.shape[0])], axis=1)
        return _normalized_density(logp)

    def _critic(self, obs_rows, act_rows):
        torch = lazy_import("torch")

        return torch.cat(self.critic(obs_rows, act_rows), dim=1).min(dim=1).values


class DeterministicActorQ(ActorQ):
    """TD3: a deterministic actor and twin critics (Q = the first critic, as TD3's actor loss).

    TD3's policy is deterministic: SB3's ``predict`` ignores ``deterministic=False`` (its exploration
    noise is a training-time ``action_noise``), so sampled actions equal the deterministic ones and
    ``noise`` is not used. pi is one-hot at the grid point nearest the actor's action, as a DQN's
    greedy policy is one-hot.
    """

    name = "deterministic actor + Q critic"

    def act(self, obs_t, deterministic, rng, noise):
        return self._to_env(self.actor(obs_t))

    def action_probs(self, obs_t):
        a = self._to_env(self.actor(obs_t)).astype(np.float64)
        grid = self.spec.action_grid.astype(np.float64)
        nearest = ((a[:, None, :] - grid[None, :, :]) ** 2).sum(axis=2).argmin(axis=1)  # first on a tie
        return _one_hot(nearest, self.spec.n_actions)

    def _critic(self, obs_rows, act_rows):
        return self.critic.q1_forward(obs_rows, act_rows).reshape(-1)


# (algorithm, continuous actions?) -> kind
KINDS: dict[tuple[str, bool], type[AgentKind]] = {
    ("PPO", False): DiscreteActorCritic, ("PPO", True): GaussianActorCritic,
    ("A2C", False): DiscreteActorCritic, ("A2C", True): GaussianActorCritic,
    ("DQN", False): QNetwork,
    ("SAC", True): SquashedGaussianActorQ,
    ("TD3", True): DeterministicActorQ,
}

# The algorithms xrl loads, by name (``--algo``, RL Zoo folders, checkpoint files); each has its kinds in KINDS.
ALGORITHMS: Registry[str] = Registry("algorithm")
for _name in ("PPO", "A2C", "DQN", "SAC", "TD3"):
    ALGORITHMS.register(_name, _name)


def make_kind(model, spec: EnvSpec, algorithm: str) -> AgentKind:
    """The implementation for this algorithm and action space; an unsupported pair says which work."""
    cls = KINDS.get((algorithm, spec.is_continuous))
    if cls is None:
        space = "continuous" if spec.is_continuous else "discrete"
        works = sorted(a for a, c in KINDS if c == spec.is_continuous)
        raise UnsupportedSpaceError(
            f"xrl does not support {algorithm} agents with {space} actions ({spec.id}); for {space} actions use"
            f" {', '.join(works)}"
        )
    return cls(model, spec, algorithm)


def q_network_algorithms() -> tuple[str, ...]:
    """The algorithms whose agents have their own Q (what the ``native`` Q-estimator reads)."""
    return tuple(dict.fromkeys(a for (a, _), cls in KINDS.items() if cls.has_q))
