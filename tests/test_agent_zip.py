"""The restricted agent loader: reading an SB3 zip never runs code from it unless the user trusts it."""

from __future__ import annotations

import base64
import pickle

import numpy as np
import pytest
from _evil import evil_weights_zip, evil_zip, marker_pickle, rewrite_zip
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xrl_core.agents.agent_zip import resolve_global, restricted_loads
from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import bundled
from xrl_core.envs.spec import ENVS
from xrl_core.foundations.errors import AgentLoadError, SpaceMismatchError, UntrustedAgentError


@pytest.fixture(scope="module")
def acrobot_zip(tiny_run):
    return tiny_run("Acrobot-v1").agent_path


@pytest.mark.parametrize("env_id", ENVS.names())
def test_bundled_agents_load_restricted_and_equal_the_trusted_load(env_id):
    path = bundled(env_id).agent
    safe, trusted = load_agent(path, env_id), load_agent(path, env_id, trust=True)
    obs = np.random.default_rng(0).normal(size=(4, safe.model.observation_space.shape[0])).astype(np.float32)
    assert np.array_equal(safe.values(obs), trusted.values(obs))
    assert np.array_equal(safe.action_probs(obs), trusted.action_probs(obs))
    # Other modules build policies from the loaded model: it is a real SB3 object.
    import stable_baselines3 as sb3

    assert isinstance(safe.model, sb3.PPO)


@pytest.mark.parametrize("entry", ["observation_space", "action_space", "policy_class", "policy_kwargs",
                                   "_last_obs", "ep_info_buffer", "some_new_entry"])
def test_a_pickle_that_writes_a_file_never_runs(acrobot_zip, tmp_path, entry):
    marker = tmp_path / "pwned"
    bad = evil_zip(acrobot_zip, tmp_path / "evil.zip", marker, entry)
    with pytest.raises(UntrustedAgentError, match=rf"'{entry}' entry needs .*open.*--trust-agent"):
        load_agent(bad, "Acrobot-v1")
    assert not marker.exists()
    # Not even when the file is also for another env (the probe: it ran before the env check).
    with pytest.raises(UntrustedAgentError):
        load_agent(bad, "LunarLander-v3")
    assert not marker.exists()


def test_the_marker_zip_is_live_when_trusted(acrobot_zip, tmp_path):
    """The payload is real: SB3's own loader, opted into, does run it."""
    marker = tmp_path / "pwned"
    bad = evil_zip(acrobot_zip, tmp_path / "evil.zip", marker, "_last_obs")
    load_agent(bad, "Acrobot-v1", trust=True)
    assert marker.exists()


@pytest.mark.parametrize("entry", ["lr_schedule", "clip_range"])
def test_schedules_are_never_unpickled(acrobot_zip, tmp_path, entry):
    marker = tmp_path / "pwned"
    agent = load_agent(evil_zip(acrobot_zip, tmp_path / "evil.zip", marker, entry), "Acrobot-v1")
    assert not marker.exists()
    assert agent.act(np.zeros((1, 6), np.float32)).shape == (1,)


def test_weights_are_read_weights_only(acrobot_zip, tmp_path):
    marker = tmp_path / "pwned"
    with pytest.raises(UntrustedAgentError, match="policy.pth"):
        load_agent(evil_weights_zip(acrobot_zip, tmp_path / "evil.zip", marker), "Acrobot-v1")
    assert not marker.exists()


def test_another_envs_agent_is_refused_before_the_model_is_built(acrobot_zip):
    with pytest.raises(SpaceMismatchError):
        load_agent(acrobot_zip, "LunarLander-v3")


def test_data_that_is_not_an_object_or_lacks_spaces(acrobot_zip, tmp_path):
    def drop(data):
        data.pop("observation_space")

    with pytest.raises(AgentLoadError, match="lacks observation_space"):
        load_agent(rewrite_zip(acrobot_zip, tmp_path / "a.zip", drop), "Acrobot-v1", algorithm="PPO")

    def garbage(data):
        data["action_space"] = {":serialized:": base64.b64encode(b"\x80\x05garbage").decode()}

    with pytest.raises(AgentLoadError, match="'action_space' entry"):
        load_agent(rewrite_zip(acrobot_zip, tmp_path / "b.zip", garbage), "Acrobot-v1")


def test_setting_attributes_of_an_allowed_class_is_refused():
    # BUILD applied to the Box class itself: would patch Box for the whole process.
    raw = (b"\x80\x04cgymnasium.spaces.box\nBox\n}(Vsample\nNubN\x85b.")
    with pytest.raises((UntrustedAgentError, AgentLoadError)):
        restricted_loads(raw)
    import gymnasium as gym

    assert callable(gym.spaces.Box.sample)


@pytest.mark.parametrize("module,name", [("builtins", "open"), ("builtins", "eval"), ("builtins", "getattr"),
                                         ("os", "system"), ("posix", "system"), ("subprocess", "Popen"),
                                         ("builtins", "__import__"), ("numpy", "load"), ("torch", "load"),
                                         ("numpy.random._pickle", "os"), ("gymnasium.spaces", "np"),
                                         ("stable_baselines3.common.policies", "th"), ("torch.optim", "os"),
                                         ("gymnasium.spaces.box", "Box.__reduce__"), ("nt", "system"),
                                         ("builtins", "bytearray"), ("builtins", "bytes"), ("builtins", "range")])
def test_globals_outside_the_allow_list_are_refused(module, name):
    with pytest.raises(UntrustedAgentError):
        resolve_global(module, name)


# -- property tests ------------------------------------------------------------------------------
DANGEROUS = [("builtins", "open"), ("builtins", "exec"), ("builtins", "eval"), ("builtins", "getattr"),
             ("os", "system"), ("subprocess", "call"), ("io", "open"), ("pathlib", "Path"), ("shutil", "rmtree"),
             ("builtins", "setattr"), ("functools", "partial"), ("operator", "attrgetter")]
ALLOWED = [("gymnasium.spaces.box", "Box"), ("numpy", "dtype"), ("numpy._core.multiarray", "_reconstruct"),
           ("collections", "deque"), ("copyreg", "_reconstructor"), ("builtins", "object"),
           ("torch.nn.modules.activation", "Tanh"), ("numpy._core.numeric", "_frombuffer")]


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


@st.composite
def hostile_pickles(draw, marker: str):
    """Opcode soups mixing allowed and forbidden globals, the marker path as an argument."""
    pieces = [b"\x80\x02"]
    for _ in range(draw(st.integers(1, 12))):
        kind = draw(st.sampled_from(["global", "bad", "str", "int", "tuple", "reduce", "build", "mark", "dict",
                                     "list", "none", "newobj"]))
        pieces.append({
            "global": lambda: _global(*draw(st.sampled_from(ALLOWED))),
            "bad": lambda: _global(*draw(st.sampled_from(DANGEROUS))),
            "str": lambda: b"X" + len(marker).to_bytes(4, "little") + marker.encode(),
            "int": lambda: b"K" + bytes([draw(st.integers(0, 255))]),
            "tuple": lambda: draw(st.sampled_from([b"\x85", b"\x86", b"\x87", b")"])),
            "reduce": lambda: b"R",
            "build": lambda: b"b",
            "mark": lambda: b"(",
            "dict": lambda: b"}",
            "list": lambda: b"]",
            "none": lambda: b"N",
            "newobj": lambda: b"\x81",
        }[kind]())
    pieces.append(b".")
    return b"".join(pieces)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_pickles_never_execute(tmp_path, data):
    marker = tmp_path / "pwned"
    raw = data.draw(st.one_of(hostile_pickles(str(marker)), st.binary(max_size=200)))
    try:
        restricted_loads(raw)
    except AgentLoadError:
        pass
    assert not marker.exists()


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.sampled_from(DANGEROUS), protocol=st.integers(2, pickle.HIGHEST_PROTOCOL))
def test_real_pickles_of_forbidden_callables_are_refused(tmp_path, payload, protocol):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            import importlib

            return (getattr(importlib.import_module(payload[0]), payload[1]), (str(marker),))

    try:
        raw = pickle.dumps(Evil(), protocol=protocol)
    except Exception:
        return
    with pytest.raises(UntrustedAgentError):
        restricted_loads(raw)
    assert not marker.exists()
    with pytest.raises(UntrustedAgentError):
        restricted_loads(marker_pickle(marker))
    assert not marker.exists()


def test_every_agent_loading_command_takes_trust_agent(acrobot_zip, tmp_path, capsys):
    """--trust-agent is the CLI's opt-in: with it SB3's own loader runs (the marker appears)."""
    from xrl_core.cli.main import main

    marker = tmp_path / "pwned"
    bad = evil_zip(acrobot_zip, tmp_path / "evil.zip", marker, "_last_obs")
    assert main(["rank", "--env", "Acrobot-v1", "--agent", str(bad), "--dataset-kind", "frozen"]) == 2
    assert "--trust-agent" in capsys.readouterr().err and not marker.exists()
    main(["inspect", "--env", "Acrobot-v1", "--agent", str(bad), "--trust-agent", "--trajectory", "987654"])
    capsys.readouterr()
    assert marker.exists()
    from xrl_core.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in ("collect", "info", "rank", "inspect", "reproduce", "explain", "render"):
        assert "--trust-agent" in sub.choices[name].format_help(), name
