"""Reading a stable-baselines3 zip without running code from it.

An SB3 zip holds a JSON ``data`` entry whose non-JSON values (spaces, schedules, the policy class,
buffers of the last rollout) are cloudpickled, and ``.pth`` files with the weights. Unpickling
can call any importable function, so a hostile file runs code the moment it is read. Here:

- every pickled entry is read by :class:`RestrictedUnpickler`, which resolves only an allow-list of
  globals: gymnasium spaces, numpy arrays, dtypes, scalars and random generators, torch activation
  and optimizer classes, SB3 policy and buffer classes and plain containers; anything else is
  refused with :class:`UntrustedAgentError` naming the class;
- schedules (``lr_schedule``, ``clip_range``, ...) and SAC/TD3's ``action_noise`` are never
  unpickled: they only matter for further training and are replaced by constants;
- weights are read with ``torch.load(weights_only=True)``, which itself refuses arbitrary objects.

:func:`decode_data` gives every pickled entry, decoded; ``load_agent`` passes them to SB3's
loader as ``custom_objects``, so SB3 never calls ``cloudpickle.loads`` itself. A user who trusts a
file can opt out (``trust=True``, ``--trust-agent``); then SB3's own loader runs.
"""

from __future__ import annotations

import base64
import functools
import importlib
import io
import json
import os
import pickle
import re
import types
import warnings
import zipfile
from pathlib import Path
from typing import ClassVar

from xrl_core.errors import AgentLoadError, UntrustedAgentError

TRUST_HINT = ("if you trust this file (you made it, or got it from someone you trust), pass --trust-agent"
              " (dashboard: tick \"I trust this file\") to load it with stable-baselines3's own loader")

# A zip entry that inflates beyond this is refused before it is read (a zip bomb, not an agent).
MAX_ENTRY_BYTES = 256 * 1024 * 1024

# Entries that SB3 pickles as functions, schedule objects or (TD3, SAC) an exploration noise object;
# they only matter for training, which xrl never does, so constants stand in and they are never unpickled.
SCHEDULE_KEYS = ("learning_rate", "lr_schedule", "clip_range", "clip_range_vf", "exploration_schedule",
                 "action_noise")


def _constant_zero(_progress: float) -> float:
    return 0.0


SCHEDULE_CONSTANTS = {"learning_rate": 0.0, "lr_schedule": _constant_zero, "clip_range": _constant_zero,
                      "clip_range_vf": None, "exploration_schedule": _constant_zero, "action_noise": None}

# No bytes, bytearray or range: called with a huge int they would allocate (or, listed, iterate) without end.
_PLAIN = {
    ("builtins", n) for n in ("set", "frozenset", "complex", "slice", "bool", "int", "float", "str", "tuple", "list",
                              "dict", "object")
} | {("collections", "deque"), ("collections", "OrderedDict"), ("collections", "defaultdict"),
     ("copyreg", "_reconstructor"),
     # DQN, SAC, TD3: the training frequency, a NamedTuple of an int and an enum
     ("stable_baselines3.common.type_aliases", "TrainFreq"),
     ("stable_baselines3.common.type_aliases", "TrainFrequencyUnit")}

_NUMPY_MODULES = {
    "numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric", "numpy._core.numeric",
    "numpy.random._pickle", "numpy.random._pcg64", "numpy.random._mt19937", "numpy.random._philox",
    "numpy.random._sfc64", "numpy.random.bit_generator", "numpy.random.mtrand", "numpy.dtypes",
}
_NUMPY_NAMES = {
    "_reconstruct", "scalar", "_frombuffer", "ndarray", "dtype", "__generator_ctor", "__bit_generator_ctor",
    "__randomstate_ctor", "PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64", "SeedSequence",
    "__pyx_unpickle_SeedSequence", "Generator", "RandomState",
}


def _class_families() -> list[tuple[re.Pattern, tuple[str, str]]]:
    """(module pattern, base class): classes allowed when they subclass the base."""
    return [
        (re.compile(r"gymnasium\.spaces(\.\w+)?"), ("gymnasium.spaces", "Space")),
        (re.compile(r"torch\.nn\.modules\.activation"), ("torch.nn", "Module")),
        (re.compile(r"torch\.optim(\.\w+)?"), ("torch.optim", "Optimizer")),
        (re.compile(r"stable_baselines3(\.\w+)*\.policies"), ("stable_baselines3.common.policies", "BasePolicy")),
        (re.compile(r"stable_baselines3\.common\.buffers"), ("stable_baselines3.common.buffers", "BaseBuffer")),
        (re.compile(r"stable_baselines3\.common\.torch_layers"),
         ("stable_baselines3.common.torch_layers", "BaseFeaturesExtractor")),
        (re.compile(r"numpy\.dtypes"), ("numpy", "dtype")),
    ]


def _import(module: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy.core is a deprecated alias of numpy._core
        return importlib.import_module(module)


def resolve_global(module: str, name: str):
    """The object a pickle's global (module, name) refers to, if the allow-list admits it; else raise."""
    ok_name = bool(re.fullmatch(r"[A-Za-z_]\w*", name)) and bool(re.fullmatch(r"[A-Za-z_][\w.]*", module))
    if ok_name:
        if (module, name) in _PLAIN:
            return getattr(_import(module), name)
        if module in _NUMPY_MODULES and (name in _NUMPY_NAMES or (module == "numpy.dtypes" and name.endswith("DType"))):
            obj = getattr(_import(module), name, None)
            if obj is not None:
                return obj
        for pattern, (base_module, base_name) in _class_families():
            if pattern.fullmatch(module):
                try:
                    obj = getattr(_import(module), name, None)
                except ImportError:
                    break
                base = getattr(_import(base_module), base_name)
                if isinstance(obj, type) and issubclass(obj, base):
                    return obj
                break
    raise UntrustedAgentError(f"{module}.{name}")


@functools.cache
def _build_types() -> tuple[type, ...]:
    """The classes whose instances a pickle may set state on (BUILD): what an SB3 zip's entries are made of."""
    import collections

    import gymnasium as gym
    import numpy as np

    return (gym.spaces.Space, np.ndarray, np.dtype, np.random.BitGenerator, np.random.SeedSequence,
            np.random.Generator, np.random.RandomState, collections.deque, collections.OrderedDict,
            collections.defaultdict)


# Containers the pickle opcodes that add items (APPEND(S), SETITEM(S), ADDITEMS) may fill.
_CONTAINER_TYPES = (list, dict, set)


def _what(obj) -> str:
    """How a refusal names the object a pickle tried to change."""
    if isinstance(obj, type):
        return f"the class {obj.__qualname__}"
    if isinstance(obj, types.ModuleType):
        return f"the module {obj.__name__}"
    if callable(obj) and hasattr(obj, "__qualname__"):
        return f"the function {getattr(obj, '__module__', None) or '?'}.{obj.__qualname__}"
    return f"an object of type {type(obj).__qualname__}"


class RestrictedUnpickler(pickle._Unpickler):
    """An unpickler that resolves only allow-listed globals and refuses persistent ids.

    The pure-Python unpickler, so that the opcodes that change an object can be checked too: BUILD
    (``__setstate__``, ``__dict__`` and slot updates) only on instances of the classes an agent's
    entries are made of (:func:`_build_types`; never on a class, a function, a module or an enum member,
    which are shared by the whole process: BUILD on numpy's ``__generator_ctor`` would set its
    ``__defaults__`` for every later caller), and APPEND(S)/SETITEM(S)/ADDITEMS only on plain
    containers and those instances.
    """

    dispatch = dict(pickle._Unpickler.dispatch)
    #: extra classes whose instances BUILD may fill (subclasses widen it, e.g. VecNormalize's stand-ins)
    extra_build_types: ClassVar[tuple[type, ...]] = ()

    def find_class(self, module: str, name: str):
        return resolve_global(module, name)

    def persistent_load(self, pid):
        raise UntrustedAgentError("a persistent id")

    def _may_change(self, obj, containers: bool) -> bool:
        import enum

        if isinstance(obj, (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType, types.MethodType,
                            types.MethodWrapperType, types.WrapperDescriptorType, types.MethodDescriptorType,
                            functools.partial, enum.Enum)):
            return False
        allowed = _build_types() + self.extra_build_types
        if containers:
            allowed += _CONTAINER_TYPES
        return isinstance(obj, allowed)

    def _guard(self, obj, how: str, containers: bool = True) -> None:
        if not self._may_change(obj, containers):
            raise UntrustedAgentError(f"{how} {_what(obj)}")

    def load_build(self):
        self._guard(self.stack[-2], "setting attributes of", containers=False)
        super().load_build()

    def load_append(self):
        self._guard(self.stack[-2], "adding items to")
        super().load_append()

    def _marked_target(self):
        """The object under the MARK (what APPENDS, SETITEMS and ADDITEMS change), before they pop it."""
        if not self.metastack or not self.metastack[-1]:
            raise pickle.UnpicklingError("an item opcode with nothing to add the items to")
        return self.metastack[-1][-1]

    def load_appends(self):
        self._guard(self._marked_target(), "adding items to")
        super().load_appends()

    def load_setitem(self):
        self._guard(self.stack[-3], "setting items of")
        super().load_setitem()

    def load_setitems(self):
        self._guard(self._marked_target(), "setting items of")
        super().load_setitems()

    def load_additems(self):
        self._guard(self._marked_target(), "adding items to")
        super().load_additems()

    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.APPEND[0]] = load_append
    dispatch[pickle.APPENDS[0]] = load_appends
    dispatch[pickle.SETITEM[0]] = load_setitem
    dispatch[pickle.SETITEMS[0]] = load_setitems
    dispatch[pickle.ADDITEMS[0]] = load_additems


def restricted_loads(raw: bytes):
    """``pickle.loads`` restricted to the allow-list; :class:`UntrustedAgentError` names what it refused."""
    try:
        return RestrictedUnpickler(io.BytesIO(raw)).load()
    except UntrustedAgentError:
        raise
    except RecursionError:
        raise AgentLoadError("a pickled entry is nested too deeply to be an agent's") from None
    except Exception as exc:  # a torn or hand-made pickle
        raise AgentLoadError(f"a pickled entry cannot be read ({type(exc).__name__}: {str(exc)[:120]})") from None


def _open(path: Path) -> zipfile.ZipFile:
    if not path.exists():
        raise AgentLoadError(f"agent file {path} does not exist; check the path")
    if path.is_dir() or not zipfile.is_zipfile(path):
        raise AgentLoadError(f"{path} is not a stable-baselines3 agent (not a zip file); save one with model.save()")
    try:
        return zipfile.ZipFile(path)
    except Exception as exc:
        raise AgentLoadError(f"{path} is not a readable stable-baselines3 agent ({type(exc).__name__})") from None


def _read_entry(zf: zipfile.ZipFile, name: str, path: Path) -> bytes:
    info = zf.getinfo(name)
    if info.file_size > MAX_ENTRY_BYTES:
        raise AgentLoadError(f"{path}: entry {name!r} inflates to {info.file_size} bytes; this is not an agent file")
    try:
        return zf.read(name)
    except Exception as exc:
        raise AgentLoadError(f"{path}: entry {name!r} cannot be read ({type(exc).__name__}); the zip is corrupt") from None


def read_zip_data(path: str | os.PathLike) -> dict:
    """The JSON ``data`` entry of an SB3 zip (pickled values still encoded), refusing anything that is not one."""
    path = Path(path)
    with _open(path) as zf:
        if "data" not in zf.namelist():
            # A cut-off agent still opens as a zip: the weights' own archive inside it has a directory.
            raise AgentLoadError(f"{path} is a zip but not a stable-baselines3 agent (no 'data' entry); if it was one,"
                                 " the file is truncated or damaged: copy or save it again (model.save())")
        raw = _read_entry(zf, "data", path)
    try:
        data = json.loads(raw)
    except Exception as exc:
        raise AgentLoadError(f"{path} is not a readable stable-baselines3 agent ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise AgentLoadError(f"{path}: its 'data' entry is not a JSON object; this is not a stable-baselines3 agent")
    return data


def is_serialized(value) -> bool:
    return isinstance(value, dict) and ":serialized:" in value


def decode_data(path: str | os.PathLike, data: dict) -> dict:
    """Every pickled entry of ``data``, decoded with the allow-list; schedules become constants.

    Raises :class:`UntrustedAgentError` (naming the entry and the class) for anything else.
    """
    decoded = {}
    for key, value in data.items():
        if not is_serialized(value):
            continue
        if key in SCHEDULE_KEYS or key.endswith("_schedule"):
            decoded[key] = SCHEDULE_CONSTANTS.get(key, _constant_zero)
            continue
        try:
            raw = base64.b64decode(str(value[":serialized:"]).encode(), validate=False)
            decoded[key] = restricted_loads(raw)
        except UntrustedAgentError as exc:
            raise UntrustedAgentError(
                f"{path}: its {key!r} entry needs {exc.args[0]}, which xrl does not unpickle from a file it cannot"
                f" trust (unpickling it could run code); {TRUST_HINT}"
            ) from None
        except AgentLoadError as exc:
            raise AgentLoadError(f"{path}: its {key!r} entry: {exc}") from None
    return decoded


def check_weights(path: str | os.PathLike) -> None:
    """Read every ``.pth`` entry with ``torch.load(weights_only=True)``; refuse one that needs more."""
    import torch

    path = Path(path)
    with _open(path) as zf:
        for name in zf.namelist():
            if os.path.splitext(name)[1] != ".pth":
                continue
            raw = _read_entry(zf, name, path)
            try:
                torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
            except pickle.UnpicklingError as exc:
                what = re.search(r"GLOBAL ([\w.]+)", str(exc))
                raise UntrustedAgentError(
                    f"{path}: its weights {name!r} need {what.group(1) if what else 'objects other than tensors'},"
                    f" which torch.load(weights_only=True) refuses; {TRUST_HINT}"
                ) from None
            except Exception as exc:
                raise AgentLoadError(f"{path}: its weights {name!r} cannot be read ({type(exc).__name__});"
                                     " the file is corrupt") from None
