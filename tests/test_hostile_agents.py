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

from xrl_core.agent_zip import _NUMPY_MODULES, _PLAIN, resolve_global, restricted_loads
from xrl_core.errors import AgentLoadError, UntrustedAgentError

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
    from xrl_core.plugins import PluginError, load_plugins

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
