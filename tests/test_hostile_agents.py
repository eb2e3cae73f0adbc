"""Hostile agents, checkpoints, RL Zoo folders and plugins (issue 30): each class of input generated,
not hand-picked, and each refused in one line (or, for the unpickler, left unable to change anything).

- the restricted unpickler sets state only on instances it built, never on an allow-listed class or
  function (every allow-listed global is tried);
- plugins (``XRL_PLUGINS``) that raise, exit or interrupt at import are one line and a non-zero exit.
"""

from __future__ import annotations

import importlib
import os
import pickle
import pkgutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from xrl_core.agents.agent_zip import _NUMPY_MODULES, _PLAIN, resolve_global, restricted_loads
from xrl_core.foundations.errors import AgentLoadError, UntrustedAgentError

ROOT = Path(__file__).resolve().parent.parent


# -- the restricted unpickler: no state set on what the allow-list resolves -------------------------------
def _allow_listed_globals() -> list[tuple[str, str]]:
    """Every (module, name) the agent allow-list resolves, found by asking it about every name of every
    module it draws from."""
    import gymnasium.spaces
    import torch.optim

    mods = set(_NUMPY_MODULES) | {m for m, _ in _PLAIN} | {"gymnasium.spaces", "torch.nn.modules.activation",
                                                          "torch.optim"}
    mods |= {f"gymnasium.spaces.{m.name}" for m in pkgutil.iter_modules(gymnasium.spaces.__path__)}
    mods |= {f"torch.optim.{m.name}" for m in pkgutil.iter_modules(torch.optim.__path__)}
    mods |= {f"stable_baselines3.{a}.policies" for a in ("common", "dqn", "sac", "td3", "ppo", "a2c")}
    mods |= {"stable_baselines3.common.buffers", "stable_baselines3.common.torch_layers"}
    found = set()
    for mod in sorted(mods):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                module = importlib.import_module(mod)
            except ImportError:
                continue
        for name in dir(module):
            try:
                resolve_global(mod, name)
            except UntrustedAgentError:
                continue
            found.add((mod, name))
    return sorted(found)


ALLOWED_GLOBALS = _allow_listed_globals()


def _state_changing_pickles(module: str, name: str) -> dict[str, bytes]:
    """Pickles that push the global and then try to change it, one per opcode that sets state."""
    glob = f"c{module}\n{name}\n".encode()
    return {
        # BUILD with a dict state: __setstate__(state) or __dict__.update(state)
        "build_dict": b"\x80\x04" + glob + b"}(V_xrl_hostile\nI1\nub.",
        # BUILD with (None, slotstate): setattr for each item, e.g. a function's __defaults__
        "build_slots": b"\x80\x04" + glob + b"N}(V__defaults__\n(I7\ntV_xrl_hostile\nI1\nu\x86b.",
        "setitem": b"\x80\x04" + glob + b"V_xrl_hostile\nI1\ns.",
        "setitems": b"\x80\x04" + glob + b"(V_xrl_hostile\nI1\nu.",
        "append": b"\x80\x04" + glob + b"I1\na.",
        "appends": b"\x80\x04" + glob + b"(I1\ne.",
        "additems": b"\x80\x04" + glob + b"(I1\n\x90.",
    }


def _snapshot(obj) -> tuple:
    d = getattr(obj, "__dict__", None)
    return (dict(d) if d is not None else None, getattr(obj, "__defaults__", None),
            getattr(obj, "__kwdefaults__", None))


def test_the_allow_list_is_enumerated():
    assert len(ALLOWED_GLOBALS) > 100  # spaces, numpy, torch activations and optimizers, SB3 policies, plain types
    assert ("numpy.random._pickle", "__generator_ctor") in ALLOWED_GLOBALS
    assert ("gymnasium.spaces.box", "Box") in ALLOWED_GLOBALS


@pytest.mark.parametrize("module,name", ALLOWED_GLOBALS)
def test_no_pickle_changes_an_allow_listed_class_or_function(module, name):
    obj = resolve_global(module, name)
    before = _snapshot(obj)
    for how, raw in _state_changing_pickles(module, name).items():
        with pytest.raises(UntrustedAgentError if how.startswith("build") else (UntrustedAgentError, AgentLoadError)):
            restricted_loads(raw)
        assert _snapshot(obj) == before, (how, module, name)
        assert not hasattr(obj, "_xrl_hostile"), how


def test_generator_ctor_defaults_cannot_be_set():
    """The attack the issue names: BUILD onto numpy's generator constructor, setting its __defaults__."""
    import numpy.random._pickle as npp

    before = npp.__generator_ctor.__defaults__
    raw = b"\x80\x04cnumpy.random._pickle\n__generator_ctor\nN}(V__defaults__\n(VMT19937\nNtu\x86b."
    with pytest.raises(UntrustedAgentError, match="function numpy.random._pickle.__generator_ctor"):
        restricted_loads(raw)
    assert npp.__generator_ctor.__defaults__ == before


def _spaces():
    """Spaces of every kind SB3 may pickle, over shapes, dtypes and seeded generators."""
    from gymnasium import spaces

    out = []
    for shape in [(1,), (3,), (2, 2), (4, 1, 2)]:
        for dtype in (np.float32, np.float64, np.int64, np.uint8):
            box = spaces.Box(low=0, high=1 if dtype != np.uint8 else 255, shape=shape, dtype=dtype, seed=1)
            box.sample()
            out.append(box)
    for n in (1, 2, 7):
        out += [spaces.Discrete(n, seed=n), spaces.Discrete(n, start=-1), spaces.MultiBinary(n),
                spaces.MultiDiscrete([n + 1] * n)]
    out += [spaces.Dict({"a": spaces.Box(0, 1, (2,)), "b": spaces.Discrete(3)}),
            spaces.Tuple((spaces.Discrete(2), spaces.Box(-1, 1, (1,))))]
    return out


@pytest.mark.parametrize("protocol", [4, 5])
def test_real_spaces_and_arrays_still_unpickle(protocol):
    """The guard only refuses changing shared objects: every kind of space (and a few arrays, a deque of
    episode infos, an OrderedDict) that SB3 saves still reads back equal."""
    import collections

    for space in _spaces():
        back = restricted_loads(pickle.dumps(space, protocol=protocol))
        assert type(back) is type(space) and back == space
    for arr in (np.arange(6, dtype=np.float32).reshape(2, 3), np.zeros(3, bool), np.array([1, 2], np.int64)):
        assert np.array_equal(restricted_loads(pickle.dumps(arr, protocol=protocol)), arr)
    buf = collections.deque([{"r": 1.0, "l": 3, "t": 0.5}], maxlen=100)
    assert restricted_loads(pickle.dumps(buf, protocol=protocol)) == buf
    od = collections.OrderedDict([("a", [1, 2]), ("b", {3})])
    assert restricted_loads(pickle.dumps(od, protocol=protocol)) == od
    rng = np.random.default_rng(3)
    assert restricted_loads(pickle.dumps(rng, protocol=protocol)).random() == np.random.default_rng(3).random()


# -- plugins -------------------------------------------------------------------------------------------
PLUGIN_BODIES = {
    "raises": "raise RuntimeError('broken plugin')",
    "raises_empty": "raise ValueError()",
    "keyboard_interrupt": "raise KeyboardInterrupt",
    "exit_0": "import sys\nsys.exit(0)",
    "exit_none": "import sys\nsys.exit()",
    "exit_1": "import sys\nsys.exit(1)",
    "exit_text": "raise SystemExit('bye\\nbye')",
    "imports_missing": "import no_such_module_xrl",
    "syntax_error": "def (:\n",
}


@pytest.mark.parametrize("case", sorted(PLUGIN_BODIES))
def test_a_plugin_that_fails_at_import_is_a_plugin_error(tmp_path, monkeypatch, case):
    from xrl_core.foundations.plugins import PluginError, load_plugins

    module = f"bad_xrl_plugin_{case}"
    (tmp_path / f"{module}.py").write_text(PLUGIN_BODIES[case] + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("XRL_PLUGINS", module)
    with pytest.raises(PluginError, match=module) as err:
        load_plugins()
    assert "\n" not in str(err.value)
    assert module not in sys.modules


@pytest.mark.parametrize("case", ["keyboard_interrupt", "exit_0", "exit_text"])
def test_a_plugin_that_fails_at_import_is_one_line_and_nonzero_in_the_cli(tmp_path, case):
    (tmp_path / "bad_xrl_plugin.py").write_text(PLUGIN_BODIES[case] + "\n")
    env = {**os.environ, "XRL_PLUGINS": "bad_xrl_plugin",
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", "envs"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode not in (0, None), (case, r.stdout[-300:])
    assert r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "bad_xrl_plugin" in r.stderr and "Traceback" not in r.stderr


# -- checkpoints: exactly the policy's parameters, finite, float32 --------------------------------------------
def _write_checkpoints(path: Path, meta: dict, arrays: dict[str, np.ndarray], rehash: bool = True) -> Path:
    """A checkpoint file written as an attacker would: raw arrays (any dtype), the meta as given, and
    (``rehash``) checksums recomputed over what is written, so that only the new checks can refuse it."""
    import json

    from xrl_core.agents.checkpoints import META_ENTRY, weights_sha256

    meta = dict(meta)
    if rehash:
        states: dict[int, dict] = {}
        for key, value in arrays.items():
            cid, name = key.split("/", 1)
            states.setdefault(int(cid[1:]), {})[name] = value
        meta["sha256"] = {str(i): weights_sha256(states.get(i, {})) for i in meta["ids"]}
    np.savez(path, **{META_ENTRY: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}, **arrays)
    return path


CKPT_ENVS = ["Acrobot-v1", "LunarLanderContinuous-v3"]  # a discrete and a continuous policy (log_std)
_BASE: dict = {}


def _base(env_id: str):
    """(agent, meta, arrays) of two of the bundled run's checkpoints."""
    if env_id not in _BASE:
        from xrl_core.agents.agent import load_agent
        from xrl_core.data.assets import bundled
        from xrl_core.agents.checkpoints import open_checkpoints

        store = open_checkpoints(bundled(env_id).folder / "checkpoints.npz")
        ids = store.ids[:2]
        meta = {**store.meta, "ids": ids, "timesteps": [store.timestep(i) for i in ids]}
        arrays = {f"c{i}/{k}": v for i in ids for k, v in store.state(i).items()}
        _BASE[env_id] = (load_agent(bundled(env_id).agent, env_id), meta, arrays)
    return _BASE[env_id]


def _param_names(env_id: str) -> list[str]:
    from xrl_core.agents.checkpoints import acting_shapes

    return sorted(acting_shapes(_base(env_id)[0].model.policy))


def _damaged(env_id: str, param: str, damage: str, path: Path) -> Path:
    agent, meta, arrays = _base(env_id)
    meta, arrays = {**meta, "params": dict(meta["params"])}, dict(arrays)
    ids = meta["ids"]
    if damage == "missing":
        del meta["params"][param]
        for i in ids:
            del arrays[f"c{i}/{param}"]
    elif damage == "extra":
        meta["params"][param + "_extra"] = [3]
        for i in ids:
            arrays[f"c{i}/{param}_extra"] = np.zeros(3, np.float32)
    elif damage in ("nan", "inf", "-inf"):
        key = f"c{ids[-1]}/{param}"
        bad = arrays[key].copy()
        bad.reshape(-1)[len(bad.reshape(-1)) // 2] = float(damage)
        arrays[key] = bad
    elif damage == "wrong_shape":  # consistent with the meta: only the policy can tell
        shape = list(meta["params"][param])
        shape[0] += 1
        meta["params"][param] = shape
        for i in ids:
            arrays[f"c{i}/{param}"] = np.zeros(shape, np.float32)
    elif damage == "shape_against_meta":
        arrays[f"c{ids[0]}/{param}"] = arrays[f"c{ids[0]}/{param}"].reshape(-1)[:-1].copy() \
            if arrays[f"c{ids[0]}/{param}"].size > 1 else np.zeros((1, 1), np.float32)
    elif damage in ("float16", "float64", "int32"):
        for i in ids:
            arrays[f"c{i}/{param}"] = arrays[f"c{i}/{param}"].astype(damage)
    else:
        raise AssertionError(damage)
    return _write_checkpoints(path, meta, arrays)


DAMAGES = {"missing": "lacks the parameter", "extra": "policy lacks", "nan": "NaN or infinite",
           "inf": "NaN or infinite", "-inf": "NaN or infinite", "wrong_shape": "is of shape",
           "shape_against_meta": "its meta says", "float16": "wrong dtype", "float64": "wrong dtype",
           "int32": "wrong dtype"}
CKPT_CASES = [(e, p, d) for e in CKPT_ENVS for p in _param_names(e) for d in DAMAGES]


@pytest.mark.parametrize("env_id,param,damage", CKPT_CASES)
def test_every_parameter_missing_non_finite_misshapen_or_mistyped_is_refused(tmp_path, env_id, param, damage):
    from xrl_core.agents.checkpoints import CheckpointError, open_checkpoints
    from xrl_core.counterfactuals.policies import checkpoint_agent

    agent = _base(env_id)[0]
    path = _damaged(env_id, param, damage, tmp_path / "checkpoints.npz")
    with pytest.raises(CheckpointError) as err:
        store = open_checkpoints(path, env_id=env_id)
        checkpoint_agent(agent, store, store.ids[0])
    message = str(err.value)
    assert DAMAGES[damage] in message and "\n" not in message, message
    if damage in ("float16", "float64", "int32"):
        assert "shape" not in message  # the dtype is wrong, not the shape
    if damage not in ("extra",):
        assert param in message


@pytest.mark.parametrize("env_id", CKPT_ENVS)
def test_the_untouched_checkpoints_still_play(tmp_path, env_id):
    from xrl_core.agents.checkpoints import open_checkpoints
    from xrl_core.counterfactuals.policies import checkpoint_agent

    agent, meta, arrays = _base(env_id)
    store = open_checkpoints(_write_checkpoints(tmp_path / "checkpoints.npz", meta, arrays), env_id=env_id)
    played = checkpoint_agent(agent, store, store.ids[-1])
    for name, value in store.state(store.ids[-1]).items():
        assert np.array_equal(played.model.policy.state_dict()[name].numpy(), value)


def test_a_checkpoint_file_emptied_of_its_weights_is_refused_by_explain(tmp_path):
    """The issue's case end to end: every weight gone, checksums recomputed; explain must not say the
    training checkpoint played the branches (the final agent would have)."""
    from xrl_core.data.assets import bundled
    from xrl_core.cli.main import main
    from xrl_core.data.dataset import load_dataset

    b = bundled("Acrobot-v1")
    _, meta, _ = _base("Acrobot-v1")
    from xrl_core.agents.checkpoints import open_checkpoints

    full = open_checkpoints(b.folder / "checkpoints.npz")
    for params in ({}, {"action_net.bias": [3]}):
        meta = {**full.meta, "params": params}
        arrays = {f"c{i}/{k}": full.state(i)[k] for i in full.ids for k in params}
        ck = _write_checkpoints(tmp_path / "checkpoints.npz", meta, arrays)
        ds = load_dataset(b.dataset("training"))
        traj = next(t for t in ds.trajectories if t.checkpoint_ids)
        import contextlib
        import io

        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["explain", "--env", "Acrobot-v1", "--dataset", str(b.dataset("training")), "--checkpoints",
                         str(ck), "--trajectory", str(traj.episode_id), "--branch-steps", "0"])
        text = err.getvalue()
        assert code == 2 and text.startswith("error: ") and len(text.strip().splitlines()) == 1, text
        assert "parameter" in text


# -- checkpoint meta fields of the wrong type ------------------------------------------------------------------
WRONG_VALUES = ["154", "", 1.5, None, True, [], {}, [["x"]], -1, 2**64, [[[[[]]]]]]
META_FIELDS = ["format", "version", "env_id", "algorithm", "run_id", "ids", "timesteps", "params", "sha256"]


def _meta_cases():
    for field in META_FIELDS:
        for value in WRONG_VALUES:
            yield field, value
    for value in ["154", 154.0, None, True, -3, [1], {"t": 1}, 2**64, "1e3"]:  # one element of a list
        yield "timesteps[0]", value
        yield "ids[0]", value
    yield "timesteps", "short"  # one fewer than ids
    yield "ids", "repeated"
    for value in ["3", [1.5], [-1], [True], ["x"], [2**40], list(range(9))]:
        yield "params[first]", value
    yield "params", {"": [3]}
    yield "sha256[0]", "zz"
    yield "sha256[0]", 5


@pytest.mark.parametrize("field,value", list(_meta_cases()), ids=lambda v: repr(v)[:30])
def test_checkpoint_meta_fields_of_the_wrong_type_are_one_line(tmp_path, field, value):
    from xrl_core.agents.checkpoints import CheckpointError, open_checkpoints

    _, meta, arrays = _base("Acrobot-v1")
    meta = {**meta, "ids": list(meta["ids"]), "timesteps": list(meta["timesteps"]), "params": dict(meta["params"])}
    _write_checkpoints(tmp_path / "ok.npz", meta, arrays)
    meta["sha256"] = dict(open_checkpoints(tmp_path / "ok.npz").meta["sha256"])
    if field.endswith("[0]"):
        key = field[:-3]
        if key == "sha256":
            meta[key][str(meta["ids"][0])] = value
        else:
            meta[key][0] = value
    elif field == "params[first]":
        meta["params"][next(iter(meta["params"]))] = value
    elif value == "short":
        meta["timesteps"] = meta["timesteps"][:-1]
    elif value == "repeated":
        meta["ids"] = [meta["ids"][0]] * len(meta["ids"])
    else:
        meta[field] = value
    path = _write_checkpoints(tmp_path / "checkpoints.npz", meta, arrays, rehash=False)
    with pytest.raises(CheckpointError) as err:
        store = open_checkpoints(path, env_id="Acrobot-v1", run_id=_base("Acrobot-v1")[1]["run_id"])
        [store.timestep(i) for i in store.ids]  # were it accepted, using it must not traceback
    assert "\n" not in str(err.value) and len(str(err.value)) < 400


# -- agent weights: NaN or infinite anywhere is refused -------------------------------------------------------
def _agent_with_weight(src: Path, dst: Path, param: str, value: float) -> Path:
    import io

    import torch
    from _evil import rewrite_zip

    import zipfile

    with zipfile.ZipFile(src) as zf:
        state = torch.load(io.BytesIO(zf.read("policy.pth")), map_location="cpu", weights_only=True)
    flat = state[param].reshape(-1)
    flat[len(flat) // 2] = value
    buf = io.BytesIO()
    torch.save(state, buf)
    return rewrite_zip(src, dst, extra={"policy.pth": buf.getvalue()})


def _agent_weight_cases():
    import io
    import zipfile

    import torch

    from xrl_core.data.assets import bundled

    values = [float("nan"), float("inf"), float("-inf")]
    for env_id in CKPT_ENVS:
        with zipfile.ZipFile(bundled(env_id).agent) as zf:
            names = sorted(torch.load(io.BytesIO(zf.read("policy.pth")), map_location="cpu", weights_only=True))
        for k, name in enumerate(names):
            yield env_id, name, values[k % 3]


@pytest.mark.parametrize("env_id,param,value", list(_agent_weight_cases()))
def test_an_agent_with_a_non_finite_weight_is_refused(tmp_path, env_id, param, value):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    bad = _agent_with_weight(bundled(env_id).agent, tmp_path / "agent.zip", param, value)
    for trust in (False, True):
        with pytest.raises(AgentLoadError, match=rf"weight {param} holds NaN or infinite") as err:
            load_agent(bad, env_id, trust=trust)
        assert "\n" not in str(err.value)


# -- agent zips whose entries are plain JSON, or pickles of the wrong kind ------------------------------------
def _serialized(obj) -> dict:
    import base64

    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(obj, protocol=5)).decode()}


PLAIN_VALUES = [{"shape": [6], "dtype": "float32"}, [6], "Box(-1.0, 1.0, (6,), float32)", 6, 1.5, None, True]
WRONG_PICKLES = [{"shape": (6,)}, [6], "Box", 6, None, np.zeros(6, np.float32)]
SPACE_ENTRIES = ["observation_space", "action_space", "policy_class"]


@pytest.mark.parametrize("entry", SPACE_ENTRIES)
def test_spaces_and_policy_class_that_are_not_pickled_ones_are_one_line(tmp_path, entry):
    from _evil import rewrite_zip

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    src = bundled("Acrobot-v1").agent
    for k, value in enumerate(PLAIN_VALUES + [_serialized(v) for v in WRONG_PICKLES]):
        def edit(data, value=value):
            data[entry] = value

        bad = rewrite_zip(src, tmp_path / f"bad{k}.zip", edit)
        with pytest.raises(AgentLoadError) as err:
            load_agent(bad, "Acrobot-v1", algorithm="PPO")
        message = str(err.value)
        assert entry in message and "\n" not in message, message
        assert "KeyError" not in message


# -- unbounded work from tiny files: run under a memory and time limit -----------------------------------------
class _Calls:
    """Pickles as a call of ``func(*args)`` (REDUCE), without building anything on this side."""

    def __init__(self, func, args) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def _bounded_cases(tmp_path: Path) -> list[tuple[str, str, str]]:
    """(label, agent zip, what must happen: a phrase of the refusal, or "loads") over widths and shapes."""
    import torch
    from _evil import rewrite_zip
    from gymnasium import spaces

    from xrl_core.data.assets import bundled

    src = bundled("Acrobot-v1").agent
    cases = []

    def add(label, edit, expect):
        cases.append((label, str(rewrite_zip(src, tmp_path / f"{label}.zip", edit)), expect))

    for w in (6000, 50_000, 10**7, 2**40):
        for form, kwargs in {"list": {"net_arch": [w, w]}, "dict": {"net_arch": {"pi": [w, w], "vf": [64]}},
                             "old": {"net_arch": [64, {"pi": [w], "vf": [w]}]},
                             "features": {"features_extractor_kwargs": {"features_dim": w}},
                             "one_wide": {"net_arch": [w]}}.items():
            add(f"kwargs_{form}_{w}", lambda d, k=kwargs: d.__setitem__("policy_kwargs", k),
                "more than the" if w > 6000 else ("could not be loaded" if form == "features" else "needs at least"))
    for bad in ("64", 64.5, -1, 0, None, [64]):
        add(f"kwargs_width_{bad!r}", lambda d, b=bad: d.__setitem__("policy_kwargs", {"net_arch": [b, 64]}),
            "not a positive integer")
    for n in (2 * 10**7, 2 * 10**8, 10**9):
        add(f"box_call_{n}", lambda d, n=n: d.__setitem__(
            "observation_space", _serialized(_Calls(spaces.Box, (0.0, 1.0, (n,), np.dtype("float32"))))), "calling")
        add(f"array_call_{n}", lambda d, n=n: d.__setitem__(
            "observation_space", _serialized(_Calls(np.ndarray, ((n,),)))), "an array of shape")
        add(f"unused_array_{n}", lambda d, n=n: d.__setitem__("_last_obs", _serialized(_Calls(np.ndarray, ((n,),)))),
            "loads")
        add(f"seed_pool_{n}", lambda d, n=n: d.__setitem__(
            "action_space", _serialized(_Calls(np.random.SeedSequence, (1, (), n)))), "SeedSequence")
        add(f"n_steps_{n}", lambda d, n=n: d.__setitem__("n_steps", n), "loads")
        add(f"n_envs_{n}", lambda d, n=n: d.__setitem__("n_envs", n), "loads")
    for size in (1200, 12000):
        mha = _Calls(torch.nn.MultiheadAttention, (size, 1))
        add(f"mha_unused_{size}", lambda d, m=mha: d.__setitem__("ep_info_buffer", _serialized(m)), "loads")
        add(f"mha_kwargs_{size}", lambda d, m=mha: d.__setitem__("policy_kwargs", _serialized({"net_arch": [64, 64],
                                                                                            "activation_fn": m})),
            "calling")
    for bad in ("2048", 2.5, -3, True, None):
        add(f"n_steps_{bad!r}", lambda d, b=bad: d.__setitem__("n_steps", b), "not a positive integer")
    return cases


_CHILD = r'''
import json, resource, sys, time
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import bundled
from xrl_core.foundations.errors import XRLError
load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1")  # imports and caches warmed
def peak():
    return int(open("/proc/self/status").read().split("VmPeak:")[1].split()[0]) * 1024
out = []
for label, path, _ in json.load(open(sys.argv[1])):
    before, t = peak(), time.perf_counter()
    try:
        load_agent(path, "Acrobot-v1")
        result = "loads"
    except XRLError as exc:
        result = "refused: " + str(exc)
    except BaseException as exc:
        result = f"CRASH {type(exc).__name__}: {exc}"[:300]
    out.append((label, result, time.perf_counter() - t, peak() - before))
json.dump(out, open(sys.argv[1] + ".out", "w"))
'''


def test_tiny_hostile_agent_files_cost_little_memory_and_time(tmp_path):
    """Every case loads (or is refused in one line) within 5 s and 300 MB more than a plain load, in a
    child process capped at 3 GB of address space (the issue's cases cost 40 s, 2.4 GB and 2.5 GB)."""
    import json

    cases = _bounded_cases(tmp_path)
    spec = tmp_path / "cases.json"
    spec.write_text(json.dumps(cases))
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(script), str(spec), str(3 * 2**30)], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    results = {label: (result, seconds, grew) for label, result, seconds, grew in json.loads((tmp_path / "cases.json.out").read_text())}
    for label, _, expect in cases:
        result, seconds, grew = results[label]
        assert not result.startswith("CRASH") and "MemoryError" not in result, (label, result)
        if expect == "loads":
            assert result == "loads", (label, result)
        else:
            assert result.startswith("refused: ") and expect in result and "\n" not in result, (label, result)
        assert seconds < 5, (label, seconds)
        assert grew < 300 * 2**20, (label, grew)


# -- RL Zoo: normalize is parsed, never evaluated; frame_stack and norm_obs must be of their types -------------
def _normalize_valid_cases():
    """Every subset of VecNormalize's settings, in both forms RL Zoo writes, with True/False and numbers."""
    import itertools

    bools, floats = ("norm_obs", "norm_reward", "training"), ("clip_obs", "clip_reward", "gamma", "epsilon")
    rng = np.random.default_rng(30)
    for r in range(0, 4):
        for keys in itertools.combinations(bools + floats, r):
            values = {k: bool(rng.integers(2)) if k in bools else float(rng.choice([10.0, 0.99, 1e-8, 5]))
                      for k in keys}
            expect = values.get("norm_obs", True)
            yield "dict(" + ", ".join(f"{k}={v!r}" for k, v in values.items()) + ")", expect
            yield "{" + ", ".join(f"'{k}': {v!r}" for k, v in values.items()) + "}", expect
            yield values, expect
    for text, expect in (("True", True), ("False", False), ("true", True), ("false", False), (True, True),
                         (False, False), ("  dict( norm_obs = False , )  ", False), ('{"norm_obs": false}', False)):
        yield text, expect


def _normalize_hostile_cases():
    """Texts that crash Python's parser (depth, size), code, and well-formed settings of the wrong type."""
    for depth in (10, 100, 1000, 10**5, 10**6):
        yield "(" * depth + ")" * depth
        yield "[" * depth
        yield "{'norm_obs': " * depth + "True" + "}" * depth
        yield "dict(norm_obs=" * depth + "True" + ")" * depth
    for size in (10**3, 10**6):
        yield "1" * size
        yield "dict(norm_obs=True, " + "clip_obs=1.0, " * size + ")"
    yield from ["__import__('os').system('true')", "dict(**{'norm_obs': True})", "lambda: True", "dict(norm_obs=1)",
                "{'norm_obs': 'no'}", "dict(norm_obs='True')", "{'norm_obs': None}", "dict(unknown=True)",
                "dict(clip_obs=True)", "dict(clip_obs='ten')", "dict(clip_obs=inf)", "{'norm_obs': True, 'norm_obs': 1}",
                "dict(norm_obs=True) + dict()", "{norm_obs: True}", "yes", "1", "", "None", "{'norm_obs': [True]}"]
    yield from [5, 1.5, None, [True], {"norm_obs": "no"}, {"norm_obs": 1}, {"clip_obs": "x"}, {"foo": True},
                {"norm_obs": None}]


@pytest.mark.parametrize("value,expect", list(_normalize_valid_cases()), ids=lambda v: repr(v)[:40])
def test_every_normalize_form_rl_zoo_writes_is_read(value, expect):
    from xrl_core.agents.zoo import config_normalizes

    assert config_normalizes({"normalize": value}, Path("config.yml")) is expect


@pytest.mark.parametrize("value", list(_normalize_hostile_cases()), ids=lambda v: repr(v)[:40])
def test_hostile_normalize_settings_are_one_line_and_never_evaluated(value, monkeypatch):
    import ast
    import builtins

    from xrl_core.agents.zoo import config_normalizes

    def never(*args, **kwargs):
        raise AssertionError("normalize was handed to Python's parser")

    monkeypatch.setattr(ast, "parse", never)
    monkeypatch.setattr(ast, "literal_eval", never)
    monkeypatch.setattr(builtins, "eval", never)
    with pytest.raises(AgentLoadError) as err:
        config_normalizes({"normalize": value}, Path("config.yml"))
    assert "\n" not in str(err.value) and len(str(err.value)) < 600


FRAME_STACKS = [(None, None), (False, None), (0, None), (1, "stacks 1 frames"), (4, "stacks 4 frames"),
                ("4", "not a number of frames"), ("four", "not a number of frames"), (4.0, "not a number of frames"),
                (True, "not a number of frames"), (-2, "not a number of frames"), ([4], "not a number of frames"),
                ({"n": 4}, "not a number of frames")]


@pytest.mark.parametrize("value,expect", FRAME_STACKS, ids=lambda v: repr(v)[:20])
def test_frame_stack_is_honoured_when_an_int_and_refused_otherwise(value, expect):
    from xrl_core.foundations.errors import XRLError
    from xrl_core.agents.zoo import check_config_applies

    if expect is None:
        check_config_applies({"frame_stack": value}, Path("config.yml"))
        return
    with pytest.raises(XRLError, match=expect) as err:
        check_config_applies({"frame_stack": value}, Path("config.yml"))
    assert "\n" not in str(err.value)


def _vecnormalize_bytes(norm_obs) -> bytes:
    """A real SB3 VecNormalize pickle (made without an env) whose norm_obs is ``norm_obs``."""
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    def rms(shape):  # made without calling the class: another test module patches and restores its __new__
        out = RunningMeanStd.__new__(RunningMeanStd)
        out.__dict__.update(mean=np.zeros(shape), var=np.ones(shape), count=1e-4)
        return out

    vn = VecNormalize.__new__(VecNormalize)
    vn.__dict__.update(obs_rms=rms((6,)), ret_rms=rms(()), clip_obs=10.0,
                       clip_reward=10.0, epsilon=1e-8, norm_obs=norm_obs, norm_reward=False, gamma=0.99,
                       training=False, venv=None, class_attributes={}, returns=None)
    return pickle.dumps(vn)


@pytest.mark.parametrize("norm_obs", ["no", "yes", "", "False", 0, 1, 1.0, None, [], [False], np.int64(0)],
                         ids=lambda v: repr(v)[:20])
def test_vecnormalize_norm_obs_must_be_a_real_bool(tmp_path, norm_obs):
    from xrl_core.agents.vecnormalize import read_vecnormalize

    path = tmp_path / "vecnormalize.pkl"
    path.write_bytes(_vecnormalize_bytes(norm_obs))
    with pytest.raises(AgentLoadError, match="norm_obs") as err:
        read_vecnormalize(path, (6,))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("norm_obs", [True, False, np.bool_(True), np.bool_(False)])
def test_vecnormalize_real_bools_are_read(tmp_path, norm_obs):
    from xrl_core.agents.vecnormalize import read_vecnormalize

    path = tmp_path / "vecnormalize.pkl"
    path.write_bytes(_vecnormalize_bytes(norm_obs))
    assert (read_vecnormalize(path, (6,)) is not None) == bool(norm_obs)


# -- a truncated agent zip is called one ------------------------------------------------------------------------
def test_a_truncated_agent_zip_is_called_truncated_wherever_it_is_cut(tmp_path):
    """Cut at every 1.5 KB: as an agent file, or unpacked as the dashboard unpacks a folder's zip, the
    refusal says the zip is truncated or corrupt (not that a folder "holds no RL Zoo model")."""
    from xrl_core.explain import uploads
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    src = bundled("Acrobot-v1").agent.read_bytes()
    for k, n in enumerate(range(10, len(src), 1499)):
        p = tmp_path / f"t{k}.zip"
        p.write_bytes(src[:n])
        with pytest.raises(AgentLoadError) as err:
            load_agent(p if uploads.is_sb3_model_zip(p) else uploads.extract_zip(p, tmp_path / f"x{k}"), "Acrobot-v1")
        message = str(err.value)
        assert ("truncated" in message or "corrupt" in message) and "holds no RL Zoo model" not in message, (n, message)


# -- zip bombs in an agent, through the trusted path too -----------------------------------------------------
def _deflate_segment(raw: bytes) -> bytes:
    """A byte-aligned, non-final run of deflate blocks holding ``raw``: such runs concatenate into one stream."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    return c.compress(raw) + c.flush(zlib.Z_FULL_FLUSH)


def _raw_zip(entries) -> bytes:
    """A zip of (name, method, compressed bytes, declared crc, declared size), the headers as given."""
    import struct

    out, cd = bytearray(), bytearray()
    for name, method, data, crc, size in entries:
        n = name.encode()
        cd += struct.pack("<4s4B4HL2L5H2L", b"PK\x01\x02", 20, 3, 20, 0, 0, method, 0, 33, crc, len(data), size,
                          len(n), 0, 0, 0, 0, 0o100644 << 16, len(out)) + n
        out += struct.pack("<4s2B4HL2L2H", b"PK\x03\x04", 20, 0, 0, method, 0, 33, crc, len(data), size, len(n), 0)
        out += n + data
    return bytes(out + cd + struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(entries), len(entries), len(cd),
                                        len(out), 0))


BOMB_GB = 2  # what zf.read() would inflate at once: over the child's limit of address space


def _bomb_cases(tmp_path):
    """Every entry of a real agent (and one added), as a deflate stream of its bytes followed by 2 GB of zeros
    that declares only its own size and CRC (zf.read() inflates it all, then cuts it to the declared size:
    the CRC passes), or as one that honestly declares 2 GB. Built from repeated 1 MB segments: a 2 MB file."""
    import zlib

    from xrl_core.data.assets import bundled

    src = bundled("Acrobot-v1").agent.read_bytes()
    with __import__("zipfile").ZipFile(__import__("io").BytesIO(src)) as zf:
        entries = [(i.filename, zf.read(i)) for i in zf.infolist()]
    zeros = _deflate_segment(b"\0" * 2**20) * (BOMB_GB * 1024)
    end = b"\x03\x00"  # an empty final block
    cases = []
    for victim in [name for name, _ in entries] + ["extra.bin"]:
        own = dict(entries).get(victim, b"")
        for kind, declared in (("lies", len(own)), ("declares_huge", BOMB_GB * 2**30)):
            rows = [(n, 8, _deflate_segment(r) + end, zlib.crc32(r), len(r)) for n, r in entries if n != victim]
            rows.append((victim, 8, _deflate_segment(own) + zeros + end, zlib.crc32(own), declared))
            path = tmp_path / f"bomb_{kind}_{victim}.zip"
            path.write_bytes(_raw_zip(rows))
            cases.append((f"{kind}[{victim}]", str(path)))
    return cases


_BOMB_CHILD = r'''
import json, resource, sys, time
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import bundled
from xrl_core.foundations.errors import XRLError
load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1", trust=True)  # imports and caches warmed
def peak():
    return int(open("/proc/self/status").read().split("VmPeak:")[1].split()[0]) * 1024
out = []
for label, path in json.load(open(sys.argv[1])):
    for trust in (True, False):
        before, t = peak(), time.perf_counter()
        try:
            load_agent(path, "Acrobot-v1", trust=trust)
            result = "loads"
        except XRLError as exc:
            result = "refused: " + str(exc)
        except BaseException as exc:
            result = f"CRASH {type(exc).__name__}: {exc}"[:300]
        out.append((f"{label} trust={trust}", result, time.perf_counter() - t, peak() - before))
json.dump(out, open(sys.argv[1] + ".out", "w"))
'''


def test_zip_bombs_in_an_agent_are_refused_within_bounds_even_trusted(tmp_path):
    """--trust-agent / the dashboard's opt-in hands the file to SB3's loader, which reads entries with zf.read():
    it is now handed a stored copy of entries inflated within the bounds, so a bomb costs the same as untrusted.
    Each case is refused in one line, within 5 s and 100 MB more than a plain load, in a child capped at 1.5 GB
    of address space more than it starts with (a bomb read whole needs 2 GB: MemoryError, a CRASH here)."""
    import json

    cases = _bomb_cases(tmp_path)
    spec = tmp_path / "cases.json"
    spec.write_text(json.dumps(cases))
    script = tmp_path / "child.py"
    script.write_text(_BOMB_CHILD)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(script), str(spec), str(3 * 2**30)], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    results = json.loads((tmp_path / "cases.json.out").read_text())
    assert len(results) == 2 * len(cases)
    for label, result, seconds, grew in results:
        assert result.startswith("refused: ") and "\n" not in result, (label, result)
        assert "inflates to" in result or "declares" in result, (label, result)
        assert seconds < 5, (label, seconds)
        assert grew < 100 * 2**20, (label, grew)


def test_a_checkpoint_file_whose_directory_and_local_headers_disagree_is_refused(tmp_path):
    """Every field a zip's directory record and local header both hold, changed in one of them, for the meta entry
    and the first and last weights of a real checkpoints.npz: one CheckpointError line, before any weight is used."""
    from _zip_mutations import zip_records, disagreements

    from xrl_core.data.assets import bundled
    from xrl_core.agents.checkpoints import CheckpointError, open_checkpoints

    src = (bundled("LunarLander-v3").folder / "checkpoints.npz").read_bytes()
    names = [r["name"] for r in zip_records(src)]
    cases = disagreements(src, only={names[0], names[1], names[-1]})
    assert len(cases) > 100
    accepted = []
    for i, (cls, detail, raw) in enumerate(cases):
        path = tmp_path / f"{i}.npz"
        path.write_bytes(raw)
        try:
            open_checkpoints(path, "LunarLander-v3")  # every checkpoint is read and checked on open
        except CheckpointError as exc:
            assert "\n" not in str(exc), (cls, detail, str(exc))
            continue
        accepted.append(f"{cls}-{detail}")
    assert not accepted, accepted
