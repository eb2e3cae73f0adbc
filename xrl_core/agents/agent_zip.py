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
import collections
import copyreg
import enum
import functools
import importlib
import io
import json
import os
import pickle
import pickletools
import re
import types
import warnings
import zipfile
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np

from xrl_core.foundations import bounded_zip
from xrl_core.foundations.errors import AgentLoadError, UntrustedAgentError
from xrl_core.foundations.lazy import lazy_import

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
    return (gym.spaces.Space, np.ndarray, np.dtype, np.random.BitGenerator, np.random.SeedSequence,
            np.random.Generator, np.random.RandomState, collections.deque, collections.OrderedDict,
            collections.defaultdict)


# An array a pickle asks numpy to allocate before filling it (``ndarray(shape)``, ``_reconstruct``): pickle and
# cloudpickle make every array as an empty one and fill it from the bytes they hold, so only a hand-made pickle asks
# for more, and this bounds it.
MAX_ARRAY_BYTES = 16 * 1024 * 1024


@functools.cache
def _constructed_classes() -> tuple[type, ...]:
    """Classes a pickle may make instances of only with ``__new__`` and state, never by calling them."""
    torch = lazy_import("torch")
    BaseBuffer = lazy_import("stable_baselines3.common.buffers").BaseBuffer
    BasePolicy = lazy_import("stable_baselines3.common.policies").BasePolicy
    BaseFeaturesExtractor = lazy_import("stable_baselines3.common.torch_layers").BaseFeaturesExtractor

    return (gym.spaces.Space, torch.nn.Module, torch.optim.Optimizer, BasePolicy, BaseBuffer, BaseFeaturesExtractor)


@functools.cache
def _numpy_reconstruct():
    core = getattr(np, "_core", None) or np.core
    return core.multiarray._reconstruct


def _bounded_array(shape, dtype) -> None:
    dims = (shape,) if isinstance(shape, int) else shape
    try:
        dims = tuple(int(d) for d in dims)
        itemsize = np.dtype(dtype).itemsize
    except Exception:  # noqa: BLE001 - numpy refuses it itself
        return
    n = 1
    for d in dims:
        n *= max(d, 0)
    if n * max(itemsize, 1) > MAX_ARRAY_BYTES:
        raise UntrustedAgentError(f"an array of shape {dims[:4]}{'...' if len(dims) > 4 else ''} ({n * itemsize} bytes)"
                                  " allocated before it is filled")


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

    # -- calls: what a pickle may make an allow-listed callable do -------------------------------------
    def _check_call(self, func, args, kwargs=None, new: bool = False) -> None:
        """Refuse calls that build, from a few bytes, something unbounded or more than an entry is made of:
        calling a space, a torch module or optimizer, an SB3 policy, buffer or extractor (its ``__init__``
        allocates what its arguments say: ``Box(shape=(2e8,))``, ``MultiheadAttention(12000)``; a pickled
        instance is made with ``__new__`` and its state instead), an array larger than an entry can hold, a
        SeedSequence with a huge pool, or ``copyreg._reconstructor`` with a base other than ``object``."""
        kwargs = kwargs or {}
        if isinstance(func, type) and not new and issubclass(func, _constructed_classes()):
            raise UntrustedAgentError(f"calling {func.__module__}.{func.__qualname__} (a pickled one is never built"
                                      " by calling its class)")
        if func is np.ndarray or func is _numpy_reconstruct():
            shape = (args[1] if len(args) > 1 else None) if func is not np.ndarray else (args[0] if args else ())
            dtype = (args[1] if len(args) > 1 else kwargs.get("dtype", float)) if func is np.ndarray else np.uint8
            _bounded_array(shape, dtype)
        elif func is copyreg._reconstructor:
            if len(args) != 3 or args[1] is not object:
                raise UntrustedAgentError("copyreg._reconstructor with a base other than object")
        elif func is np.random.SeedSequence:
            pool = kwargs.get("pool_size", args[2] if len(args) > 2 else 4)
            if not isinstance(pool, int) or isinstance(pool, bool) or not 1 <= pool <= 64:
                raise UntrustedAgentError(f"a SeedSequence with a pool of {str(pool)[:20]} words")

    def load_reduce(self):
        self._check_call(self.stack[-2], self.stack[-1] if isinstance(self.stack[-1], tuple) else ())
        super().load_reduce()

    def load_newobj(self):
        self._check_call(self.stack[-2], self.stack[-1] if isinstance(self.stack[-1], tuple) else (), new=True)
        super().load_newobj()

    def load_newobj_ex(self):
        kwargs = self.stack[-1] if isinstance(self.stack[-1], dict) else {}
        self._check_call(self.stack[-3], self.stack[-2] if isinstance(self.stack[-2], tuple) else (), kwargs, new=True)
        super().load_newobj_ex()

    def _instantiate(self, klass, args):
        self._check_call(klass, tuple(args), new=not args and isinstance(klass, type))
        super()._instantiate(klass, args)

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex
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
        if path.is_file():
            with open(path, "rb") as f:
                if f.read(4) == b"PK\x03\x04":  # it starts as a zip, but its directory at the end is gone
                    raise AgentLoadError(f"{path} is a truncated or corrupt zip (it starts as one, but its end is"
                                         " missing or damaged); copy or save the agent again (model.save())")
        raise AgentLoadError(f"{path} is not a stable-baselines3 agent (not a zip file); save one with model.save()")
    directory(path)  # its structure whole, before zipfile reads any of it
    try:
        return zipfile.ZipFile(path)
    except Exception as exc:
        raise AgentLoadError(f"{path} is not a readable stable-baselines3 agent ({type(exc).__name__})") from None


# An agent's entries in all (stable-baselines3's loader is handed a stored copy of them, read with the bounds).
MAX_AGENT_BYTES = 512 * 1024 * 1024
MAX_AGENT_ENTRIES = 2000


def directory(path) -> list:
    """The zip's entries, its whole structure checked (:func:`xrl_core.foundations.bounded_zip.read_directory`): a zip whose
    directory and local headers disagree (names, name lengths, flags, methods, CRCs, sizes, offsets) is refused,
    so that no reader sees other entries than the checks did."""
    try:
        with open(path, "rb") as f:
            return bounded_zip.read_directory(f, MAX_AGENT_ENTRIES)
    except bounded_zip.ZipStructureError as exc:
        raise AgentLoadError(f"{path} is a truncated or corrupt zip: it {exc}; copy or save the agent again"
                             " (model.save())") from None
    except OSError as exc:
        raise AgentLoadError(f"{path} cannot be read ({type(exc).__name__}: {exc.strerror})") from None


def _read_entry(zf: zipfile.ZipFile, name: str, path: Path) -> bytes:
    """One entry, inflated in blocks up to its declared size and no further (zf.read() inflates the whole stream
    in one call, however small the entry says it is: a 300 KB entry declaring 10 bytes took 650 MB before its
    CRC failed); its CRC and its stream's end are checked."""
    info = zf.getinfo(name)
    if info.file_size > MAX_ENTRY_BYTES:
        raise AgentLoadError(f"{path}: entry {name!r} inflates to {info.file_size} bytes; this is not an agent file")
    entry = next((e for e in directory(path) if e.header_offset == info.header_offset and e.name == name), None)
    if entry is None:
        raise AgentLoadError(f"{path}: entry {name!r} is not where its directory says; the zip is corrupt")
    try:
        with open(path, "rb") as f:
            return bounded_zip.read_entry(f, entry, MAX_ENTRY_BYTES)
    except (bounded_zip.ZipStructureError, OSError) as exc:
        raise AgentLoadError(f"{path}: entry {name!r} cannot be read (it {str(exc)[:200]}); the zip is corrupt") from None


def verified_copy(path) -> io.BytesIO:
    """The agent zip at ``path`` as an in-memory zip of its entries, each read as :func:`_read_entry` reads one,
    stored uncompressed: what stable-baselines3's loader (which reads entries with ``ZipFile.read``, without
    bounds) is handed, trusted or not, so it only ever reads bytes already inflated within the bounds."""
    entries = directory(path)
    big = next((e for e in entries if e.file_size > MAX_ENTRY_BYTES), None)
    if big is not None:
        raise AgentLoadError(f"{path}: entry {big.name!r} inflates to {big.file_size} bytes; this is not an agent file")
    try:
        with open(path, "rb") as f:
            return bounded_zip.stored_copy(f, entries, MAX_ENTRY_BYTES, MAX_AGENT_BYTES)
    except (bounded_zip.ZipStructureError, OSError) as exc:
        raise AgentLoadError(f"{path} cannot be read (it {str(exc)[:200]}); the zip is corrupt: copy or save the"
                             " agent again (model.save())") from None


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


# The pickled entries loading an agent for inference needs; the rest (the last rollout's observations,
# ep_info_buffer, ...) are checked against the allow-list without being built, and stand-ins take their place.
NEEDED_ENTRIES = ("observation_space", "action_space", "policy_class", "policy_kwargs", "train_freq")
# Entries SB3 builds buffers from at load; xrl never trains, so its defaults stand in (and never allocate much).
BUFFER_STAND_INS = {"rollout_buffer_class": None, "rollout_buffer_kwargs": {}, "replay_buffer_class": None,
                    "replay_buffer_kwargs": {}}


def _stand_in(key: str):
    if key in BUFFER_STAND_INS:
        return BUFFER_STAND_INS[key]
    return collections.deque(maxlen=100) if key.endswith("_buffer") else None


def scan_pickle(raw: bytes) -> None:
    """Check every global a pickle names against the allow-list without running or building anything.

    A STACK_GLOBAL must take its module and name from the strings (or memoized strings) pushed just
    before it, as pickle and cloudpickle write them; anything else is refused. A pickle too broken to
    scan raises :class:`AgentLoadError`.
    """
    memo: dict = {}
    recent: list = []  # the values of the last few pushes: a str, or None for anything else
    strings = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}
    try:
        for op, arg, _ in pickletools.genops(raw):
            name = op.name
            if name in ("PERSID", "BINPERSID"):
                raise UntrustedAgentError("a persistent id")
            if name in ("GLOBAL", "INST"):
                module, _, attr = str(arg).partition(" ")
                resolve_global(module, attr)
                recent.append(None)
            elif name == "STACK_GLOBAL":
                if len(recent) < 2 or not all(isinstance(v, str) for v in recent[-2:]):
                    raise UntrustedAgentError("a global whose name is computed")
                resolve_global(recent[-2], recent[-1])
                recent[-2:] = [None]
            elif name in strings:
                recent.append(str(arg))
            elif name == "MEMOIZE":
                memo[len(memo)] = recent[-1] if recent else None
            elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
                memo[int(arg)] = recent[-1] if recent else None
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                recent.append(memo.get(int(arg)))
            elif name not in ("PROTO", "FRAME", "STOP", "MARK"):
                recent.append(None)
            if len(recent) > 8:
                del recent[:-4]
    except UntrustedAgentError:
        raise
    except Exception as exc:  # noqa: BLE001 - a torn or hand-made pickle
        raise AgentLoadError(f"a pickled entry cannot be read ({type(exc).__name__}: {str(exc)[:120]})") from None


def decode_data(path: str | os.PathLike, data: dict, needed: tuple[str, ...] | None = None) -> dict:
    """Every pickled entry of ``data``, decoded with the allow-list; schedules become constants.

    With ``needed``, only those entries are built; every other pickled entry is scanned
    (:func:`scan_pickle`: refused if it names anything outside the allow-list) and a stand-in
    (``None``, an empty deque for ``*_buffer``, SB3's default buffers) takes its place, so nothing
    xrl does not use is constructed. Raises :class:`UntrustedAgentError` (naming the entry and the
    class) for anything else.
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
            if needed is not None and key not in needed:
                scan_pickle(raw)
                decoded[key] = _stand_in(key)
            else:
                decoded[key] = restricted_loads(raw)
        except UntrustedAgentError as exc:
            raise UntrustedAgentError(
                f"{path}: its {key!r} entry needs {exc.args[0]}, which xrl does not unpickle from a file it cannot"
                f" trust (unpickling it could run code or build without bound); {TRUST_HINT}"
            ) from None
        except AgentLoadError as exc:
            raise AgentLoadError(f"{path}: its {key!r} entry: {exc}") from None
    for key in BUFFER_STAND_INS:
        if needed is not None and key in data:
            decoded[key] = BUFFER_STAND_INS[key]
    return decoded


def check_weights(path: str | os.PathLike) -> int:
    """Read every ``.pth`` entry with ``torch.load(weights_only=True)``; refuse one that needs more.

    Returns how many numbers the policy's weights (``policy.pth``) hold: what bounds the network
    ``policy_kwargs`` may ask SB3 to build (:func:`check_policy_size`).
    """
    torch = lazy_import("torch")

    path = Path(path)
    n_policy = 0
    with _open(path) as zf:
        for name in zf.namelist():
            if os.path.splitext(name)[1] != ".pth":
                continue
            raw = _read_entry(zf, name, path)
            try:
                loaded = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
            except pickle.UnpicklingError as exc:
                what = re.search(r"GLOBAL ([\w.]+)", str(exc))
                raise UntrustedAgentError(
                    f"{path}: its weights {name!r} need {what.group(1) if what else 'objects other than tensors'},"
                    f" which torch.load(weights_only=True) refuses; {TRUST_HINT}"
                ) from None
            except Exception as exc:
                raise AgentLoadError(f"{path}: its weights {name!r} cannot be read ({type(exc).__name__});"
                                     " the file is corrupt") from None
            if name == "policy.pth" and isinstance(loaded, dict):
                n_policy = sum(int(v.numel()) for v in loaded.values() if isinstance(v, torch.Tensor))
    return n_policy


# policy_kwargs: how deep and how many items xrl reads before it is sure the network is bounded.
MAX_KWARGS_DEPTH = 8
MAX_KWARGS_ITEMS = 10_000


def _kwargs_ints(value, where: str, depth: int = 0, seen: list | None = None) -> list[tuple[str, int]]:
    """Every integer in ``policy_kwargs`` with where it sits; refuses what is too deep or too many."""
    seen = [] if seen is None else seen
    if depth > MAX_KWARGS_DEPTH or len(seen) > MAX_KWARGS_ITEMS:
        raise AgentLoadError(f"policy_kwargs nests deeper or holds more than an agent's ({where})")
    if isinstance(value, bool):
        return seen
    if isinstance(value, int):
        seen.append((where, value))
    elif isinstance(value, dict):
        for k, v in list(value.items())[:MAX_KWARGS_ITEMS + 1]:
            _kwargs_ints(v, f"{where}.{k}", depth + 1, seen)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(list(value)[:MAX_KWARGS_ITEMS + 1]):
            _kwargs_ints(v, f"{where}[{i}]", depth + 1, seen)
    return seen


def _width_lists(net_arch) -> list[list]:
    """The lists of layer widths ``net_arch`` names (a list, a dict of lists, or SB3's old shared-then-dict form)."""
    if isinstance(net_arch, dict):
        return [v for v in net_arch.values() if isinstance(v, (list, tuple))]
    if isinstance(net_arch, (list, tuple)):
        shared = [w for w in net_arch if not isinstance(w, dict)]
        out = [shared]
        for w in net_arch:
            if isinstance(w, dict):
                out += [shared + list(v) for v in w.values() if isinstance(v, (list, tuple))]
        return out
    return []


def check_policy_size(path, policy_kwargs, n_weights: int, obs_dim: int = 1, act_dim: int = 1) -> None:
    """Refuse ``policy_kwargs`` that ask for a network larger than the weights the file holds, before SB3
    builds it: a few edited bytes (``"net_arch": [6000, 6000]``) would cost minutes of CPU and gigabytes.

    Every width must be a positive integer; any integer (a width, ``features_dim``, ``n_critics``) may be
    no larger than the number of weights (a layer of width w has at least w of them), and the layers each
    list of widths names (obs -> w1 -> ... -> actions) at least w_i * w_(i+1) weights each.
    """
    if not isinstance(policy_kwargs, dict):
        return
    budget = max(int(n_weights), 0) + 1024
    for where, value in _kwargs_ints(policy_kwargs, "policy_kwargs"):
        if value > budget:
            raise AgentLoadError(f"{path}: its {where} is {value}, more than the {n_weights} weights its policy.pth holds"
                                 " could ever fill; the file was edited or is another network's: save it again")
    net_arch = policy_kwargs.get("net_arch")
    for widths in _width_lists(net_arch):
        if not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in widths):
            raise AgentLoadError(f"{path}: its policy_kwargs net_arch {str(net_arch)[:80]} has a width that is not a"
                                 " positive integer; save the agent again")
        layers = [obs_dim, *widths, act_dim]
        need = sum(a * b + b for a, b in zip(layers, layers[1:]))
        if need > budget:
            raise AgentLoadError(f"{path}: its policy_kwargs net_arch {str(net_arch)[:80]} needs at least {need} weights,"
                                 f" but its policy.pth holds {n_weights}; the file was edited or is another network's:"
                                 " save it again")

