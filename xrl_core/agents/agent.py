"""Loading stable-baselines3 agents and batched access to what the metrics need.

An :class:`Agent` wraps an SB3 model (PPO, A2C, DQN, SAC or TD3) for one env and answers, for a
batch of observations: actions (deterministic or sampled with given noise), ``V(o)``, ``pi(.|o)``
over the env's action set or action grid, and, for DQN, SAC and TD3, their own Q-values. What each
of these is for each kind of agent is in :mod:`xrl_core.agents.kinds`.

Two precisions. Acting (:meth:`Agent.act`, hence the rollout engines, collection and replay) runs the
agent's own float32 networks, exactly as SB3 does, so that actions are the agent's. The analysis
(:meth:`Agent.values`, :meth:`Agent.action_probs`, :meth:`Agent.q_values`: everything scored,
ranked and tabulated) runs a float64 copy of the weights on float64 inputs (normalized in float64),
so that its figures agree across CPUs, BLAS builds and thread counts to float64 rounding, where
float32 kernels differ in the fifth digit (docs/METRICS.md, "Precision").

:func:`load_agent` takes a model zip or an RL Zoo run folder (:mod:`xrl_core.agents.zoo`), whose
``vecnormalize.pkl`` then normalizes the observations inside the Agent.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import gymnasium as gym
import numpy as np

from xrl_core.agents import zoo
from xrl_core.agents.agent_zip import (
    NEEDED_ENTRIES,
    _constant_zero,
    check_policy_size,
    check_weights,
    decode_data,
    is_serialized,
    read_zip_data,
    verified_copy,
)
from xrl_core.agents.kinds import ALGORITHMS, AgentKind, make_kind
from xrl_core.agents.vecnormalize import ObsNormalizer
from xrl_core.agents.zoo import read_zoo_folder
from xrl_core.envs.spec import EnvSpec, get_env_spec, make_env
from xrl_core.foundations.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError
from xrl_core.foundations.io import file_sha256
from xrl_core.foundations.lazy import lazy_import


class Policy(Protocol):
    """Anything that maps a batch of observations to env actions; sampled (``deterministic=False``)
    with the given per-row ``noise`` (uniforms for discrete actions, standard normals for continuous)."""

    def act(self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None,
            noise: np.ndarray | None = None) -> np.ndarray: ...


# Schedules are pickled closures; a zip from another Python or SB3 version may not unpickle them.
# They only matter for further training, so they are replaced by constants.
CUSTOM_OBJECTS = {"learning_rate": 0.0, "lr_schedule": _constant_zero, "clip_range": _constant_zero, "clip_range_vf": None}


# The policy class's module names the algorithm; the hyperparameters only one algorithm stores
# tell it when the module is not readable (a hand-edited or foreign zip).
POLICY_MODULES = {"stable_baselines3.dqn.policies": "DQN", "stable_baselines3.sac.policies": "SAC",
                  "stable_baselines3.td3.policies": "TD3"}


def detect_algorithm(data: dict) -> str:
    """PPO, A2C, DQN, SAC or TD3, from the hyperparameters a zip stores."""
    policy = data.get("policy_class")
    module = policy.get("__module__") if isinstance(policy, dict) else None
    if module in POLICY_MODULES:
        return POLICY_MODULES[module]
    if "dqn" in json.dumps(policy or "").lower() or "exploration_final_eps" in data:
        return "DQN"
    if "target_entropy" in data or "ent_coef_optimizer" in data:
        return "SAC"
    if "policy_delay" in data or "target_policy_noise" in data:
        return "TD3"
    if "clip_range" in data or "n_epochs" in data:
        return "PPO"
    if "gae_lambda" in data:
        return "A2C"
    raise AgentLoadError("cannot tell the algorithm of this agent; pass it explicitly (--algo PPO|A2C|DQN|SAC|TD3)")


def algorithm_of(path: str | os.PathLike, env_id: str) -> str:
    """The algorithm of an agent file or RL Zoo run folder, read from the zip's JSON entry and the
    folder's layout: nothing unpickled, no torch (what the dashboard's sidebar offers depends on it)."""
    model = Path(path)
    if model.is_dir():
        run = read_zoo_folder(model, env_id)
        if run.algorithm:
            return run.algorithm
        model = run.model
    return detect_algorithm(read_zip_data(model))


def _space_summary(space) -> str:
    if isinstance(space, gym.spaces.Discrete):
        return f"Discrete({space.n})"
    if isinstance(space, gym.spaces.Box):
        return f"Box(shape={space.shape})"
    return type(space).__name__


def check_spaces(model_obs, model_act, env, env_id: str, name: str = "the agent") -> None:
    """Refuse an agent (``name``: how the message calls it, e.g. its file) whose spaces are not ``env_id``'s."""
    env_obs, env_act = env.observation_space, env.action_space
    for what, space in (("observation", model_obs), ("action", model_act)):
        if isinstance(space, gym.spaces.Box) and not (
                np.shape(getattr(space, "low", None)) == np.shape(getattr(space, "high", None)) == space.shape):
            raise AgentLoadError(f"{name}: its {what} space's bounds do not have its shape {space.shape}; the file was"
                                 " edited or is damaged: save it again")
    if not isinstance(model_act, (gym.spaces.Discrete, gym.spaces.Box)):
        raise UnsupportedSpaceError(
            f"the agent's action space {_space_summary(model_act)} is not supported; use Discrete or Box actions"
        )
    if getattr(model_obs, "shape", None) != env_obs.shape:
        raise SpaceMismatchError(
            f"{name} observes {_space_summary(model_obs)} but {env_id} gives {_space_summary(env_obs)};"
            f" this agent was trained for another env; pass the env it was trained on"
        )
    same_act = type(model_act) is type(env_act) and (
        (isinstance(env_act, gym.spaces.Discrete) and model_act.n == env_act.n)
        or (isinstance(env_act, gym.spaces.Box) and model_act.shape == env_act.shape)
    )
    if not same_act:
        raise SpaceMismatchError(
            f"{name} acts in {_space_summary(model_act)} but {env_id} takes {_space_summary(env_act)};"
            " this agent was trained for another env; pass the env it was trained on"
            + (" (LunarLander-v3 is discrete, LunarLanderContinuous-v3 continuous)" if "LunarLander" in env_id else "")
        )


@functools.cache
def _float64_obs_type():
    """A Tensor subclass whose ``.float()`` keeps float64: SB3's ``preprocess_obs`` casts Box
    observations with ``.float()``, which would round the analysis input to float32 and meet float64
    weights. Ops on it give it again, so the whole forward pass stays float64."""
    torch = lazy_import("torch")

    class Float64Obs(torch.Tensor):
        def float(self, *args, **kwargs):
            return self

    return Float64Obs


def float64_model(model):
    """A shallow copy of an SB3 ``model`` whose policy is a float64 deep copy (and SB3's aliases of
    the policy's parts, e.g. a DQN's ``q_net``, point into that copy)."""
    torch = lazy_import("torch")

    policy = copy.deepcopy(model.policy).to(torch.float64)
    clone = copy.copy(model)
    clone.policy = policy
    for name in ("q_net", "q_net_target", "actor", "actor_target", "critic", "critic_target"):
        if name in vars(model) and hasattr(policy, name):
            setattr(clone, name, getattr(policy, name))
    return clone


class InferenceOnlyOptimizer:
    """Stands in for the policy's optimizer: xrl never trains a loaded agent.

    Building the real one (Adam) imports ``torch._dynamo``, which costs over a second and a half
    on every load, most of a cold dashboard start.
    """

    def __init__(self, params=None, lr: float = 0.0, **kwargs) -> None:
        self.param_groups: list = []

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict, strict: bool = True) -> None:
        pass  # the saved optimizer state only matters for further training

    def zero_grad(self, set_to_none: bool = True) -> None:
        pass

    def step(self, closure=None):
        raise RuntimeError("agents loaded by xrl are for inference only; load with stable_baselines3 to train")


def _inference_kwargs(policy_kwargs) -> dict:
    policy_kwargs = dict(policy_kwargs or {})
    policy_kwargs["optimizer_class"] = InferenceOnlyOptimizer
    policy_kwargs.pop("optimizer_kwargs", None)
    return policy_kwargs


def _trusted_objects(source) -> dict:
    """``custom_objects`` for a trusted file: SB3 unpickles it; constant schedules, the stand-in optimizer.
    ``source``: the file's :func:`~xrl_core.agents.agent_zip.verified_copy` (SB3 reads entries without bounds)."""
    load_from_zip_file = lazy_import("stable_baselines3.common.save_util").load_from_zip_file

    source.seek(0)
    data, _, _ = load_from_zip_file(source, device="cpu", custom_objects=CUSTOM_OBJECTS, load_data=True)
    return {**CUSTOM_OBJECTS, "policy_kwargs": _inference_kwargs((data or {}).get("policy_kwargs"))}


# Sizes SB3 allocates buffers from when it loads (a rollout buffer of n_steps x n_envs rows, a replay buffer
# of buffer_size): xrl never trains, so the model is built with 1 and the file's values put back after.
SIZE_KEYS = ("n_steps", "buffer_size", "n_envs")
MAX_SIZE = 2**40


def _size_overrides(path: Path, data: dict) -> dict:
    """``{key: (1, the file's value)}`` for the sizes the file holds; refuses one that is not a positive integer."""
    out = {}
    for key in SIZE_KEYS:
        if key not in data:
            continue
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_SIZE:
            raise AgentLoadError(f"{path}: its {key} {str(value)[:40]!r} is not a positive integer; this is not a"
                                 " stable-baselines3 agent, or it was edited: save it again")
        out[key] = (1, value)
    return out


def _restricted_objects(path: Path, data: dict) -> dict:
    """``custom_objects`` holding every pickled entry, decoded by the allow-list (so SB3 unpickles nothing);
    only the entries loading needs are built (:data:`~xrl_core.agents.agent_zip.NEEDED_ENTRIES`)."""
    missing = [k for k in ("observation_space", "action_space", "policy_class") if k not in data]
    if missing:
        raise AgentLoadError(f"{path} lacks {', '.join(missing)}; it is not a stable-baselines3 agent")
    for key in ("observation_space", "action_space", "policy_class"):
        if not is_serialized(data[key]):
            raise AgentLoadError(f"{path}: its {key} is plain JSON ({type(data[key]).__name__}), not the pickled"
                                 f" {'space' if key.endswith('space') else 'class'} model.save() writes; this is not a"
                                 " stable-baselines3 agent, or it was edited: save it again")
    decoded = decode_data(path, data, needed=NEEDED_ENTRIES)
    for key in ("observation_space", "action_space"):
        if not isinstance(decoded[key], gym.spaces.Space):
            raise AgentLoadError(f"{path}: its {key} is a {type(decoded[key]).__name__}, not a gymnasium space; this is"
                                 " not a stable-baselines3 agent, or it was edited: save it again")
    if not isinstance(decoded["policy_class"], type):
        raise AgentLoadError(f"{path}: its policy_class is a {type(decoded['policy_class']).__name__}, not a policy"
                             " class; this is not a stable-baselines3 agent, or it was edited: save it again")
    kwargs = decoded.get("policy_kwargs", data.get("policy_kwargs"))
    if kwargs is not None and not isinstance(kwargs, dict):
        raise AgentLoadError(f"{path}: its policy_kwargs entry is not a dict; this is not a stable-baselines3 agent")
    leftover = [k for k, v in data.items() if is_serialized(v) and k not in decoded]
    if leftover:  # never reached: decode_data covers every pickled entry; SB3 would unpickle these
        raise AgentLoadError(f"{path}: entries {leftover} were not decoded")
    return {**decoded, **CUSTOM_OBJECTS, "policy_kwargs": _inference_kwargs(kwargs)}


@dataclass
class Agent:
    """An SB3 model bound to one supported env, with its observation normalization if it has one.

    How it acts and what V, pi and Q are is one :class:`~xrl_core.agents.kinds.AgentKind`, picked at
    construction from the algorithm and the action space. ``normalizer`` (an RL Zoo folder's
    ``vecnormalize.pkl``) is applied to every observation before the policy and the critic see it;
    callers always pass raw observations.
    """

    model: object
    spec: EnvSpec
    algorithm: str
    path: Path | None = None
    sha256: str | None = None
    normalizer: ObsNormalizer | None = None

    def __getstate__(self) -> dict:
        # The float64 analysis copy and the device lookup are caches of this process, made again on
        # demand; the copy's tensors are of a local Tensor subclass that does not pickle (worker
        # processes and Streamlit's caches pickle agents).
        return {k: v for k, v in self.__dict__.items() if k not in ("_analysis_for", "_device_for")}

    def __post_init__(self) -> None:
        self.kind: AgentKind = make_kind(self.model, self.spec, self.algorithm)

    @property
    def env_id(self) -> str:
        return self.spec.id

    @property
    def has_critic(self) -> bool:
        """A state-value critic of its own (PPO, A2C); the others' V is read off their Q."""
        return not self.kind.has_q

    @property
    def has_q(self) -> bool:
        """Its own Q(o, a) (DQN, SAC, TD3), which the ``native`` Q-estimator reads."""
        return self.kind.has_q

    def __repr__(self) -> str:
        norm = ", normalized observations" if self.normalizer is not None else ""
        return f"Agent({self.algorithm}, env={self.env_id!r}, path={str(self.path)!r}{norm})"

    def _obs_tensor(self, obs: np.ndarray, dtype=np.float32):
        torch = lazy_import("torch")

        obs = np.asarray(obs, dtype=dtype)
        if obs.ndim == 1:
            obs = obs[None]
        if self.normalizer is not None:
            obs = self.normalizer(obs, dtype)
        elif not obs.flags.writeable:  # a read-only view (e.g. of a dataset): torch wants memory it may write
            obs = obs.copy()
        return torch.as_tensor(obs, device=self._policy_device())

    def _analysis(self):
        """(kind over a float64 copy of the policy, float64 observation tensor maker) for V, pi and Q.

        The copy is made once per policy object and made again if the policy is another object (a
        checkpoint's) or its weights were written in place (torch counts writes in ``_version``)."""
        policy = self.model.policy
        versions = tuple(p._version for p in policy.parameters())
        held = self.__dict__.get("_analysis_for")
        if held is None or held[0] is not policy or held[1] != versions:
            kind = make_kind(float64_model(self.model), self.spec, self.algorithm)
            held = self.__dict__["_analysis_for"] = (policy, versions, kind)
        return held[2]

    def _analysis_obs(self, obs: np.ndarray):
        return self._obs_tensor(obs, np.float64).as_subclass(_float64_obs_type())

    def _policy_device(self):
        """The policy's device, looked up once per policy object: SB3's ``policy.device`` walks every
        parameter, and the rollout engines ask a tick at a time (xrl keeps its models on the CPU)."""
        policy = self.model.policy
        held = self.__dict__.get("_device_for")
        if held is None or held[0] is not policy:
            held = self.__dict__["_device_for"] = (policy, policy.device)
        return held[1]

    # -- public batched API --------------------------------------------------------------------
    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """Env actions for a batch: (N,) ints for discrete envs, (N, dim) float32 (in bounds) for continuous.

        Sampling uses ``noise`` if given (uniforms of shape (N,) for discrete actions, standard
        normals of shape (N, dim) for continuous ones), else draws it from ``rng``. Passing noise
        drawn per episode makes a sampled episode independent of what else is in the batch. A TD3
        agent's policy is deterministic: it ignores ``deterministic=False`` as SB3 does.
        """
        torch = lazy_import("torch")

        with torch.no_grad():
            return self.kind.act(self._obs_tensor(obs), deterministic, rng, noise)

    def values(self, obs: np.ndarray) -> np.ndarray:
        """V(o) for a batch, shape (N,): the critic; max_a Q for a DQN; max over the grid of Q for SAC, TD3.

        Like :meth:`action_probs` and :meth:`q_values`, in float64 (module doc)."""
        torch = lazy_import("torch")

        with torch.no_grad():
            return self._analysis().values(self._analysis_obs(obs))

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        """pi(.|o) over the env's actions, or over the action grid (density at grid points, normalized).

        Shape (N, K). A DQN's greedy policy and TD3's deterministic one give one-hot rows.
        """
        torch = lazy_import("torch")

        with torch.no_grad():
            return self._analysis().action_probs(self._analysis_obs(obs))

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """The agent's own Q(o, .) over the actions or grid points, shape (N, K) (DQN, SAC, TD3)."""
        torch = lazy_import("torch")

        with torch.no_grad():
            return self._analysis().q_values(self._analysis_obs(obs))


def load_agent(path: str | os.PathLike, env_id: str, algorithm: str | None = None, trust: bool = False) -> Agent:
    """Load an SB3 zip, or an RL Zoo run folder, for ``env_id``; the algorithm is read from the file unless given.

    By default nothing in the file is executed: pickled entries go through the allow-list of
    :mod:`xrl_core.agents.agent_zip` and a file that needs more is refused (:class:`UntrustedAgentError`).
    ``trust=True`` runs SB3's own loader, which unpickles whatever the file holds. A folder (or a
    zip inside an RL Zoo run folder) is read by :func:`xrl_core.agents.zoo.read_zoo_folder`: its model,
    its ``config.yml`` and its ``vecnormalize.pkl`` (read by the same rules).
    """
    spec = get_env_spec(env_id)
    path = Path(path)
    run = zoo.read_zoo_folder(path, env_id) if path.is_dir() or zoo.is_zoo_model(path, env_id) else None
    if run is not None:
        path = run.model
        algorithm = algorithm or run.algorithm
    model, algo = _load_model(path, spec, algorithm, trust)
    normalizer = zoo.load_normalizer(run, model.observation_space.shape, trust=trust) if run else None
    sha256 = file_sha256(path)
    if normalizer is not None:  # the outputs depend on both files: caches keyed by the agent see both
        sha256 = hashlib.sha256(f"{sha256}+vecnormalize:{normalizer.sha256}".encode()).hexdigest()
    return Agent(model=model, spec=spec, algorithm=algo, path=path, sha256=sha256,
                 normalizer=normalizer)


def _load_model(path: Path, spec: EnvSpec, algorithm: str | None, trust: bool):
    sb3 = lazy_import("stable_baselines3")

    env_id = spec.id
    data = read_zip_data(path)
    algo = ALGORITHMS[algorithm.upper()] if algorithm else detect_algorithm(data)
    cls = getattr(sb3, algo)
    env = make_env(env_id)
    # What SB3 reads, trusted or not: the entries inflated within the bounds, never the file itself.
    source = verified_copy(path)
    try:
        if trust:
            custom_objects = _trusted_objects(source)
        else:
            custom_objects = _restricted_objects(path, data)
            # Refuse another env's agent before building anything from it.
            check_spaces(custom_objects["observation_space"], custom_objects["action_space"], env, env_id,
                         f"the agent {path}")
            n_weights = check_weights(path)
            # Before SB3 builds the network: no wider than the weights the file holds.
            check_policy_size(path, custom_objects.get("policy_kwargs"), n_weights)
        sizes = _size_overrides(path, data)
        custom_objects = {**custom_objects, **{k: small for k, (small, _) in sizes.items()}}
        try:
            source.seek(0)
            model = cls.load(source, device="cpu", custom_objects=custom_objects)
        except Exception as exc:
            try:
                said = detect_algorithm(data)
            except AgentLoadError:
                said = None
            fix = (f"the file looks like {said}: pass --algo {said}, or drop --algo" if said and said != algo
                   else "if it is another algorithm pass --algo")
            raise AgentLoadError(
                f"{path} could not be loaded as {algo} ({type(exc).__name__}: {str(exc)[:200]}); {fix}"
            ) from None
        for key, (_, value) in sizes.items():
            setattr(model, key, value)
        check_spaces(model.observation_space, model.action_space, env, env_id, f"the agent {path}")
        check_finite_weights(model.policy, path)
    finally:
        env.close()
    return model, algo


def check_finite_weights(policy, path) -> None:
    """Refuse a policy with a NaN or infinite weight: every action and value it gives would be garbage."""
    torch = lazy_import("torch")

    for name, value in policy.state_dict().items():
        if torch.is_floating_point(value) and not bool(torch.isfinite(value).all()):
            raise AgentLoadError(f"{path}: its weight {name} holds NaN or infinite values; no agent acts with those:"
                                 " the file is corrupt or hand-edited, save it again (model.save())")
