"""An RL Zoo run's ``vecnormalize.pkl``, read without running code from it, as an observation normalizer.

SB3's ``VecNormalize.save`` pickles the whole wrapper (minus the wrapped env): its running mean
and variance of observations (``obs_rms``, a ``RunningMeanStd``) and of returns, ``clip_obs``,
``epsilon``, flags, the spaces and the last observations. ``VecNormalize.load`` unpickles it, which
can run any code a hostile file names. Here :class:`VecNormalizeUnpickler` admits only what such a
pickle holds: numpy arrays, dtypes and scalars, gymnasium spaces, plain containers, and the two
SB3 classes, which it replaces by inert stand-ins (so neither their ``__setstate__`` nor any other
method of theirs runs; the state lands in a plain ``__dict__``). Anything else is refused with
one line naming ``--trust-agent``; with it, the file is unpickled as SB3 does.

Only observation normalization is applied (``obs_rms``, ``clip_obs``, ``epsilon``; none if
``norm_obs`` is false): reward normalization matters for training alone.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np

from xrl_core.agents.agent_zip import _NUMPY_MODULES, _NUMPY_NAMES, _PLAIN, TRUST_HINT, RestrictedUnpickler, _import
from xrl_core.foundations.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError, UntrustedAgentError

# A VecNormalize pickle is a few kilobytes (two running statistics and the last observations).
MAX_PICKLE_BYTES = 64 * 1024 * 1024


class PickledVecNormalize:
    """Stands in for SB3's ``VecNormalize`` while unpickling: holds its state, runs none of its code."""


class PickledRunningMeanStd:
    """Stands in for SB3's ``RunningMeanStd``."""


STAND_INS = {
    ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): PickledVecNormalize,
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): PickledRunningMeanStd,
}


def _resolve(module: str, name: str):
    if (module, name) in STAND_INS:
        return STAND_INS[(module, name)]
    if (module, name) in _PLAIN and module in ("builtins", "collections", "copyreg"):
        return getattr(_import(module), name)
    if module in _NUMPY_MODULES and (name in _NUMPY_NAMES or (module == "numpy.dtypes" and name.endswith("DType"))):
        obj = getattr(_import(module), name, None)
        if obj is not None:
            return obj
    if module.startswith("gymnasium.spaces") and name.isidentifier():
        try:
            obj = getattr(_import(module), name, None)
        except ImportError:
            obj = None
        if isinstance(obj, type) and issubclass(obj, gym.spaces.Space):
            return obj
    raise UntrustedAgentError(f"{module}.{name}")


class VecNormalizeUnpickler(RestrictedUnpickler):
    """The agent zip's restricted unpickler (no persistent ids, state set only on instances of allowed classes),
    narrowed further; BUILD may also fill the two stand-ins."""

    dispatch: ClassVar[dict] = dict(RestrictedUnpickler.dispatch)
    extra_build_types: ClassVar[tuple[type, ...]] = (PickledVecNormalize, PickledRunningMeanStd)

    def find_class(self, module: str, name: str):
        return _resolve(module, name)


@dataclass(frozen=True, eq=False)
class ObsNormalizer:
    """``clip((o - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` as float32, as VecNormalize does
    (as ``dtype`` if given: the analysis path asks for float64, :class:`xrl_core.agents.agent.Agent`)."""

    mean: np.ndarray = field(repr=False)
    var: np.ndarray = field(repr=False)
    clip_obs: float
    epsilon: float
    sha256: str = ""  # of the file it was read from

    def __call__(self, obs: np.ndarray, dtype=np.float32) -> np.ndarray:
        obs = np.asarray(obs)
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs,
                       self.clip_obs).astype(dtype)


def _state(obj) -> dict:
    return vars(obj) if hasattr(obj, "__dict__") else {}


def _positive(state: dict, key: str, path: Path) -> float:
    value = state.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not math.isfinite(value) \
            or value <= 0:
        raise AgentLoadError(f"{path}: its {key} is {value!r}, not a positive number; this is not a VecNormalize file")
    return float(value)


def normalizer_from_state(obj, path: Path, obs_shape: tuple | None, sha256: str = "") -> ObsNormalizer | None:
    """The observation normalizer of an unpickled VecNormalize (real or stand-in); None if ``norm_obs`` is off."""
    kind = type(obj).__name__
    if kind not in ("VecNormalize", "PickledVecNormalize"):
        raise AgentLoadError(f"{path} holds a {kind}, not a VecNormalize; save it with VecNormalize.save()")
    state = _state(obj)
    norm_obs = state.get("norm_obs", True)
    if not isinstance(norm_obs, (bool, np.bool_)):
        raise AgentLoadError(f"{path}: its norm_obs is {str(norm_obs)[:40]!r}, not True or False; this is not a"
                             " VecNormalize file, or it was edited: save it again with VecNormalize.save()")
    if not norm_obs:
        return None
    rms = state.get("obs_rms")
    if isinstance(rms, dict):
        raise UnsupportedSpaceError(f"{path} normalizes dict observations; xrl supports Box observations")
    if type(rms).__name__ not in ("RunningMeanStd", "PickledRunningMeanStd"):
        raise AgentLoadError(f"{path} has no observation statistics (obs_rms); this is not a VecNormalize file")
    rstate = _state(rms)
    mean, var = rstate.get("mean"), rstate.get("var")
    if not (isinstance(mean, np.ndarray) and isinstance(var, np.ndarray) and mean.shape == var.shape
            and mean.dtype.kind == "f" and var.dtype.kind == "f"):
        raise AgentLoadError(f"{path}: its obs_rms mean and var are not float arrays of one shape;"
                             " this is not a VecNormalize file")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
        raise AgentLoadError(f"{path}: its observation statistics are not finite (or a variance is negative);"
                             " the file is broken")
    if obs_shape is not None and mean.shape != tuple(obs_shape):
        raise SpaceMismatchError(f"{path} normalizes observations of shape {mean.shape}, the agent observes"
                                 f" {tuple(obs_shape)}; this vecnormalize.pkl belongs to another run")
    return ObsNormalizer(mean=mean.astype(np.float64), var=var.astype(np.float64),
                         clip_obs=_positive(state, "clip_obs", path), epsilon=_positive(state, "epsilon", path),
                         sha256=sha256)


def read_vecnormalize(path: str | os.PathLike, obs_shape: tuple | None = None,
                      trust: bool = False) -> ObsNormalizer | None:
    """The observation normalizer saved in ``path`` (None if it does not normalize observations).

    Without ``trust`` nothing in the file runs (:class:`VecNormalizeUnpickler`); a file that needs
    more is refused with :class:`UntrustedAgentError`. With it, the file is unpickled as
    ``VecNormalize.load`` does (the wrapper's own ``__setstate__`` runs).
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError:
        raise AgentLoadError(f"{path} cannot be read; check the path") from None
    if size > MAX_PICKLE_BYTES:
        raise AgentLoadError(f"{path} is {size} bytes; a vecnormalize.pkl is a few kilobytes, this is not one")
    raw = path.read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    if trust:
        try:
            obj = pickle.loads(raw)
        except Exception as exc:  # noqa: BLE001 - whatever a trusted file raises is one line
            raise AgentLoadError(f"{path} cannot be unpickled ({type(exc).__name__}: {str(exc)[:120]})") from None
        return normalizer_from_state(obj, path, obs_shape, sha)
    try:
        obj = VecNormalizeUnpickler(io.BytesIO(raw)).load()
    except UntrustedAgentError as exc:
        raise UntrustedAgentError(
            f"{path} needs {exc.args[0]}, which is not part of a VecNormalize file and which xrl does not unpickle"
            f" from a file it cannot trust (unpickling it could run code); {TRUST_HINT}"
        ) from None
    except RecursionError:
        raise AgentLoadError(f"{path} is nested too deeply to be a VecNormalize file") from None
    except Exception as exc:  # noqa: BLE001 - a torn or hand-made pickle is one line
        raise AgentLoadError(f"{path} is not a readable VecNormalize file ({type(exc).__name__}: {str(exc)[:120]});"
                             " save it with VecNormalize.save()") from None
    return normalizer_from_state(obj, path, obs_shape, sha)
