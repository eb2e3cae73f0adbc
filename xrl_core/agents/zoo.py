"""RL Zoo run folders: which model zip, which ``vecnormalize.pkl`` and what ``config.yml`` says.

rl_zoo3's ``train.py`` writes one folder per run, ``logs/<algo>/<env>_<n>/``::

    <env>.zip                  the final model (what rl_zoo3's enjoy loads by default)
    best_model.zip             the best by evaluation (enjoy --load-best), if evaluation ran
    rl_model_<steps>_steps.zip checkpoints (enjoy --load-checkpoint), if saved
    <env>/config.yml           the hyperparameters (normalize, env_wrapper, frame_stack, ...)
    <env>/vecnormalize.pkl     the observation statistics, when normalize is set

:func:`read_zoo_folder` picks the model the same way (the final model, else the best, else the
newest checkpoint), reads ``config.yml`` with ``yaml.safe_load`` rules (plus RL Zoo's one
non-safe tag, an ``OrderedDict`` of pairs, built as a plain dict; nothing is imported and no
string is evaluated), and reads ``vecnormalize.pkl`` through :mod:`xrl_core.agents.vecnormalize` when the
config normalizes (or, without a config, when the file is there). A zip given directly that sits
in such a folder gets the folder's normalization too, so it is never silently fed raw observations.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import yaml

from xrl_core.agents.kinds import ALGORITHMS
from xrl_core.agents.vecnormalize import ObsNormalizer, read_vecnormalize
from xrl_core.foundations.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError

MAX_CONFIG_BYTES = 1024 * 1024
ORDERED_DICT_TAG = "tag:yaml.org,2002:python/object/apply:collections.OrderedDict"


@dataclass(frozen=True)
class ZooRun:
    """What one RL Zoo run folder holds, as xrl uses it."""

    folder: Path
    model: Path
    env_id: str | None  # the env the run was trained on, from its layout
    algorithm: str | None  # from the folder above the run (logs/<algo>/), upper-case, if it is one
    config: dict = field(default_factory=dict, repr=False)
    vecnormalize: Path | None = None
    normalize: bool = False


def _safe_loader():
    class ZooConfigLoader(yaml.SafeLoader):
        """SafeLoader that also reads RL Zoo's ``!!python/object/apply:collections.OrderedDict``."""

    def ordered_dict(loader, node):
        pairs = loader.construct_sequence(node.value[0], deep=True) if isinstance(node, yaml.SequenceNode) \
            and node.value else []
        out = {}
        for pair in pairs:
            if not (isinstance(pair, list) and len(pair) == 2):
                raise yaml.constructor.ConstructorError(None, None, "an OrderedDict entry is not a [key, value] pair",
                                                        node.start_mark)
            out[pair[0]] = pair[1]
        return out

    ZooConfigLoader.add_constructor(ORDERED_DICT_TAG, ordered_dict)
    return ZooConfigLoader


def read_config(path: str | os.PathLike) -> dict:
    """An RL Zoo ``config.yml`` (or ``args.yml``) as a dict, safely; one clear error if it is not one."""
    path = Path(path)
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise AgentLoadError(f"{path} is larger than an RL Zoo config; pass the model .zip itself")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_safe_loader())
    except Exception as exc:  # noqa: BLE001 - any YAML error (or a refused tag) is one line
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise AgentLoadError(f"{path} is not a readable RL Zoo config ({first}); pass the model .zip itself") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise AgentLoadError(f"{path} is not a mapping of hyperparameters; pass the model .zip itself")
    return data


# What RL Zoo's ``normalize`` may set (VecNormalize's keyword arguments xrl understands), by value type.
NORMALIZE_BOOL_KEYS = ("norm_obs", "norm_reward", "training")
NORMALIZE_FLOAT_KEYS = ("clip_obs", "clip_reward", "gamma", "epsilon")
MAX_NORMALIZE_CHARS = 1000
_NUMBER = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")
_BOOLS = {"True": True, "False": False, "true": True, "false": False}


def _normalize_value(key: str, value, text) -> bool | float:
    def refuse(why: str):
        raise AgentLoadError(f"{why} in the normalize setting {str(text)[:80]!r}; RL Zoo writes true, false or"
                             " dict(norm_obs=..., norm_reward=...) with True/False and numbers: fix config.yml or pass"
                             " the model .zip itself")

    if key in NORMALIZE_BOOL_KEYS:
        if isinstance(value, str):
            value = _BOOLS.get(value.strip(), value)
        if not isinstance(value, bool):
            refuse(f"{key} is {str(value)[:40]!r}, not True or False,")
        return value
    if key in NORMALIZE_FLOAT_KEYS:
        if isinstance(value, str):
            value = float(value) if _NUMBER.fullmatch(value.strip()) else value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            refuse(f"{key} is {str(value)[:40]!r}, not a number,")
        return float(value)
    refuse(f"{str(key)[:40]!r} is not a VecNormalize setting xrl knows ({', '.join(NORMALIZE_BOOL_KEYS + NORMALIZE_FLOAT_KEYS)})")


def _parse_normalize_text(text: str) -> bool | dict:
    """The forms RL Zoo writes for ``normalize``, parsed without evaluating anything as Python: ``true``/``false``
    (any case of True/False), ``{'norm_obs': True, 'clip_obs': 10.0}`` and ``dict(norm_obs=True, ...)``, flat,
    with known keys and True/False or number values. Anything else is refused in one line."""
    def refuse():
        raise AgentLoadError(f"its normalize setting {text[:80]!r}{'...' if len(text) > 80 else ''} is not a literal dict or"
                             " bool of the forms RL Zoo writes (true, false, or dict(norm_obs=..., norm_reward=...) with"
                             " True/False and numbers);"
                             " fix config.yml or pass the model .zip itself")

    stripped = text.strip()
    if len(stripped) > MAX_NORMALIZE_CHARS:
        refuse()
    if stripped in _BOOLS:
        return _BOOLS[stripped]
    m = re.fullmatch(r"\{(.*)\}", stripped, re.S) or re.fullmatch(r"dict\((.*)\)", stripped, re.S)
    if m is None:
        refuse()
    body = m.group(1).strip()
    out: dict = {}
    if not body:
        return out
    item = (re.compile(r"\s*(['\"])(\w+)\1\s*:\s*([^,:'\"=(){}\[\]]+?)\s*") if stripped.startswith("{")
            else re.compile(r"\s*()(\w+)\s*=\s*([^,:'\"=(){}\[\]]+?)\s*"))
    parts = body.split(",")
    if parts[-1].strip() == "":  # a trailing comma
        parts = parts[:-1]
    for part in parts:
        pm = item.fullmatch(part)
        if pm is None or pm.group(2) in out:
            refuse()
        out[pm.group(2)] = pm.group(3)
    return out


def config_normalizes(config: dict, path: Path) -> bool:
    """Whether the run normalized observations, from ``normalize`` as RL Zoo writes it (a bool, a dict, or the
    text of one: never evaluated as Python, :func:`_parse_normalize_text`)."""
    value = config.get("normalize", False)
    try:
        if isinstance(value, str):
            value = _parse_normalize_text(value)
        if isinstance(value, bool):
            return value
        if isinstance(value, dict):
            settings = {str(k): _normalize_value(str(k), v, config.get("normalize")) for k, v in value.items()}
            return bool(settings.get("norm_obs", True))
    except AgentLoadError as exc:
        raise AgentLoadError(f"{path}: {exc}") from None
    raise AgentLoadError(f"{path}: its normalize setting {str(value)[:60]!r} is of type {type(value).__name__}, not"
                         " true, false or a dict of VecNormalize settings; fix config.yml or pass the model .zip itself")


def check_config_applies(config: dict, path: Path) -> None:
    """Refuse settings that change the observations in ways xrl does not reproduce."""
    wrapper = config.get("env_wrapper")
    if wrapper:
        raise UnsupportedSpaceError(
            f"{path}: the run wraps its env in {str(wrapper)[:120]}, which xrl does not apply (it would run code named"
            " by the file and change the observations); use an agent trained on the plain env"
        )
    stack = config.get("frame_stack")
    if stack is None or stack is False or (isinstance(stack, int) and not isinstance(stack, bool) and stack == 0):
        return
    if not isinstance(stack, int) or isinstance(stack, bool) or stack < 0:
        raise AgentLoadError(f"{path}: its frame_stack {str(stack)[:40]!r} is not a number of frames (RL Zoo writes an"
                             " integer, or false); fix config.yml or pass the model .zip itself")
    raise UnsupportedSpaceError(f"{path}: the run stacks {stack} frames, which xrl does not apply; use an agent"
                                " trained without frame_stack")


def _steps(p: Path) -> int:
    m = re.search(r"_(\d+)_steps\.zip$", p.name)
    return int(m.group(1)) if m else -1


def pick_model(folder: Path, env_id: str | None) -> Path:
    """RL Zoo's order: the final model ``<env>.zip``, else ``best_model.zip``, else the newest checkpoint."""
    candidates = ([folder / f"{env_id}.zip"] if env_id else []) + [folder / "best_model.zip"]
    for c in candidates:
        if c.is_file():
            return c
    checkpoints = sorted(folder.glob("rl_model_*_steps.zip"), key=_steps)
    if checkpoints:
        return checkpoints[-1]
    others = sorted(p for p in folder.glob("*.zip") if p.is_file())
    if len(others) == 1:
        return others[0]
    if any((d / "data.pkl").is_file() and ((d / "byteorder").is_file() or (d / ".format_version").is_file()
                                           or (d / "version").is_file()) for d in (folder, *folder.glob("*/"))):
        raise AgentLoadError(f"the folder {folder} holds the inside of a PyTorch weights file, not an RL Zoo run: the zip"
                             " it came from is a truncated or corrupt model .zip; copy or save it again (model.save())")
    listed = ", ".join(p.name for p in others) or "none"
    raise AgentLoadError(f"the folder {folder} holds no RL Zoo model (<env>.zip, best_model.zip or rl_model_*_steps.zip;"
                         f" zips found: {listed}); pass the model .zip itself")


def _run_params(folder: Path) -> tuple[str | None, Path | None]:
    """The env of a run folder and its parameter sub-folder (the one holding config.yml or vecnormalize.pkl).

    The env is ``env`` in that sub-folder's args.yml, else the sub-folder's name (RL Zoo names it after the
    env), else the run folder's name before ``_N`` if Gymnasium knows that id.
    """
    subs = [d for d in sorted(folder.iterdir()) if d.is_dir() and
            ((d / "config.yml").is_file() or (d / "vecnormalize.pkl").is_file())]
    if len(subs) == 1:
        args = subs[0] / "args.yml"
        env = read_config(args).get("env") if args.is_file() else None
        if env is not None and not (isinstance(env, str) and env.strip()):
            raise AgentLoadError(f"{args}: its env {env!r} is not an environment id; fix args.yml or pass the model"
                                 " .zip itself")
        return (env or subs[0].name), subs[0]
    m = re.fullmatch(r"(.+)_\d+", folder.name)
    if m is None:
        return None, None

    # Only a name Gymnasium knows: an unpacked upload's folder may be called anything.
    return (m.group(1) if m.group(1) in gym.registry else None), None


def is_zoo_model(path: Path, env_id: str) -> bool:
    """A zip inside an RL Zoo run folder (its ``<env>/`` sub-folder has config.yml or vecnormalize.pkl)."""
    params = path.parent / env_id
    return path.is_file() and ((params / "config.yml").is_file() or (params / "vecnormalize.pkl").is_file())


def read_zoo_folder(path: str | os.PathLike, env_id: str) -> ZooRun:
    """The run in ``path`` (an RL Zoo run folder, or a model zip inside one) for ``env_id``."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    try:
        return _read_run(path, folder, env_id)
    except OSError as exc:
        raise AgentLoadError(f"the RL Zoo folder {folder} cannot be read ({type(exc).__name__}: {exc.strerror or exc});"
                             " check its permissions") from None


def _read_run(path: Path, folder: Path, env_id: str) -> ZooRun:
    run_env, params = _run_params(folder)
    if run_env is not None and run_env != env_id:
        raise SpaceMismatchError(f"the RL Zoo run {folder} was trained on {run_env}, not {env_id}; pass --env {run_env}")
    params = params or folder / env_id
    model = path if path.is_file() else pick_model(folder, env_id)
    config_path = params / "config.yml"
    config = read_config(config_path) if config_path.is_file() else {}
    if config:
        check_config_applies(config, config_path)
    pkl = params / "vecnormalize.pkl"
    normalize = config_normalizes(config, config_path) if config else pkl.is_file()
    if normalize and not pkl.is_file():
        raise AgentLoadError(f"{config_path} says the run normalized observations but {pkl} is missing; copy it from"
                             " the run")
    algo = folder.parent.name.upper()
    return ZooRun(folder=folder, model=model, env_id=run_env, algorithm=algo if algo in ALGORITHMS else None,
                  config=config, vecnormalize=pkl if normalize else None, normalize=normalize)


def load_normalizer(run: ZooRun, obs_shape: tuple, trust: bool = False) -> ObsNormalizer | None:
    return read_vecnormalize(run.vecnormalize, obs_shape, trust=trust) if run.vecnormalize else None
