"""RL Zoo run folders: the model, config.yml and vecnormalize.pkl, read without running code from them."""

from __future__ import annotations

import pickle
import shutil
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import yaml
from _evil import WritesMarker, marker_pickle
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_agent_zip import hostile_pickles

from xrl_core.agents.agent import load_agent
from xrl_core.foundations.errors import (
    AgentLoadError,
    SpaceMismatchError,
    UnsupportedSpaceError,
    UntrustedAgentError,
)
from xrl_core.agents.vecnormalize import ObsNormalizer, read_vecnormalize
from xrl_core.agents.zoo import config_normalizes, pick_model, read_config

ENV = "Acrobot-v1"


def _zoo_config(**extra) -> OrderedDict:
    """Hyperparameters as RL Zoo saves them: an OrderedDict, which yaml.dump tags as a Python object."""
    return OrderedDict([("n_envs", 1), ("n_steps", 256), ("normalize", "dict(norm_obs=True, norm_reward=False)"),
                        ("policy", "MlpPolicy"), ("policy_kwargs", "dict(net_arch=[32, 32])"), *extra.items()])


@pytest.fixture(scope="module")
def zoo_run(tmp_path_factory):
    """A PPO trained with VecNormalize (clip_obs=5 so the clip matters), saved in RL Zoo's layout."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make(ENV)]), norm_reward=True, clip_obs=5.0)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=64, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small network: more threads only contend
    try:
        model.learn(1024)
    finally:
        torch.set_num_threads(threads)
    folder = tmp_path_factory.mktemp("logs") / "ppo" / f"{ENV}_1"
    params = folder / ENV
    params.mkdir(parents=True)
    model.save(folder / f"{ENV}.zip")
    venv.save(params / "vecnormalize.pkl")
    (params / "config.yml").write_text(yaml.dump(_zoo_config()))
    (params / "args.yml").write_text(yaml.dump(OrderedDict([("algo", "ppo"), ("env", ENV)])))
    venv.training = False
    return folder, model, venv


def _raw_observations(n: int = 64) -> np.ndarray:
    """Observations as the env gives them, from a few random-action episodes."""
    import gymnasium as gym

    env = gym.make(ENV)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    out = [obs]
    while len(out) < n:
        obs, _, term, trunc, _ = env.step(int(rng.integers(3)))
        out.append(obs)
        if term or trunc:
            obs, _ = env.reset(seed=len(out))
    return np.array(out, np.float32)


def test_rl_zoo_config_is_an_ordered_dict_yaml_safe_load_refuses():
    text = yaml.dump(_zoo_config())
    assert text.startswith("!!python/object/apply:collections.OrderedDict")  # the real format
    with pytest.raises(yaml.YAMLError):
        yaml.safe_load(text)


def test_actions_through_the_folder_equal_sb3_predict_on_normalized_observations(zoo_run):
    folder, model, venv = zoo_run
    agent = load_agent(folder, ENV)
    assert agent.normalizer is not None and agent.path == folder / f"{ENV}.zip" and agent.algorithm == "PPO"
    raw = _raw_observations()
    normalized = venv.normalize_obs(raw)
    assert np.abs(normalized).max() <= 5.0 and not np.array_equal(normalized, raw)
    expected, _ = model.predict(normalized, deterministic=True)
    assert np.array_equal(agent.act(raw), expected)
    import torch

    with torch.no_grad():
        v = model.policy.predict_values(torch.as_tensor(normalized)).flatten().numpy().astype(np.float64)
    np.testing.assert_allclose(agent.values(raw), v, rtol=1e-5, atol=1e-6)  # V in float64, here float32
    # Without the statistics the same weights act otherwise on some observation: the normalization is live.
    bare = load_agent(folder / f"{ENV}.zip", ENV, algorithm="PPO")  # inside the folder: still normalized
    assert bare.normalizer is not None
    shutil.copy(folder / f"{ENV}.zip", folder.parent / "alone.zip")
    alone = load_agent(folder.parent / "alone.zip", ENV)
    assert alone.normalizer is None and not np.array_equal(alone.values(raw), v)
    # The agent's identity covers both files (caches keyed by it see a changed vecnormalize.pkl).
    assert agent.sha256 != alone.sha256


def test_the_trusted_path_reads_the_same_statistics(zoo_run):
    folder, _, venv = zoo_run
    safe, trusted = read_vecnormalize(folder / ENV / "vecnormalize.pkl"), read_vecnormalize(
        folder / ENV / "vecnormalize.pkl", trust=True)
    for n in (safe, trusted):
        assert isinstance(n, ObsNormalizer)
        assert np.array_equal(n.mean, venv.obs_rms.mean) and np.array_equal(n.var, venv.obs_rms.var)
        assert n.clip_obs == 5.0 and n.epsilon == venv.epsilon


def test_collected_observations_stay_raw(zoo_run, tmp_path):
    import gymnasium as gym

    from xrl_core.training.collect import collect

    agent = load_agent(zoo_run[0], ENV)
    ds = collect(agent, 2, seed=3)
    obs0, _ = gym.make(ENV).reset(seed=int(ds.trajectories[0].seed))
    assert np.array_equal(ds.trajectories[0].observations[0], obs0)


def test_model_choice_follows_rl_zoo(tmp_path, zoo_run):
    folder = tmp_path / f"{ENV}_2"
    folder.mkdir()
    src = zoo_run[0] / f"{ENV}.zip"
    with pytest.raises(AgentLoadError, match="holds no RL Zoo model"):
        pick_model(folder, ENV)
    for name in ("rl_model_1000_steps.zip", "rl_model_20000_steps.zip", "rl_model_3000_steps.zip"):
        shutil.copy(src, folder / name)
    assert pick_model(folder, ENV).name == "rl_model_20000_steps.zip"  # the newest checkpoint, by steps
    shutil.copy(src, folder / "best_model.zip")
    assert pick_model(folder, ENV).name == "best_model.zip"
    shutil.copy(src, folder / f"{ENV}.zip")
    assert pick_model(folder, ENV).name == f"{ENV}.zip"  # the final model, what rl_zoo3's enjoy loads
    # No config.yml or vecnormalize.pkl: a plain folder of zips, unnormalized.
    assert load_agent(folder, ENV).normalizer is None


def _copy_run(zoo_run, tmp_path) -> Path:
    dst = tmp_path / "ppo" / f"{ENV}_1"
    shutil.copytree(zoo_run[0], dst)
    return dst


@pytest.mark.parametrize("edit, error, message", [
    (lambda p: (p / ENV / "vecnormalize.pkl").unlink(), AgentLoadError, "vecnormalize.pkl is missing"),
    (lambda p: (p / ENV / "config.yml").write_text(yaml.dump(_zoo_config(env_wrapper="sb3_contrib.TimeFeatureWrapper"))),
     UnsupportedSpaceError, "wraps its env in sb3_contrib.TimeFeatureWrapper"),
    (lambda p: (p / ENV / "config.yml").write_text(yaml.dump(_zoo_config(frame_stack=4))), UnsupportedSpaceError,
     "stacks 4 frames"),
    (lambda p: (p / ENV / "config.yml").write_text("normalize: __import__('os').system('true')\n"), AgentLoadError,
     "not a literal dict"),
    (lambda p: (p / ENV / "config.yml").write_text("!!python/object/apply:os.system ['true']\n"), AgentLoadError,
     "not a readable RL Zoo config"),
    (lambda p: (p / ENV / "config.yml").write_text("- a list\n"), AgentLoadError, "not a mapping"),
    (lambda p: ((p / ENV / "args.yml").unlink(), (p / ENV).rename(p / "CartPole-v1")), SpaceMismatchError,
     "trained on CartPole-v1, not Acrobot-v1; pass --env CartPole-v1"),
    (lambda p: (p / ENV / "args.yml").write_text("env: MountainCar-v0\n"), SpaceMismatchError,
     "trained on MountainCar-v0, not Acrobot-v1; pass --env MountainCar-v0"),
    (lambda p: (p / ENV / "vecnormalize.pkl").write_bytes(pickle.dumps({"obs_rms": 1})), AgentLoadError,
     "holds a dict, not a VecNormalize"),
    (lambda p: (p / ENV / "vecnormalize.pkl").write_bytes(b"garbage"), AgentLoadError, "not a readable VecNormalize"),
])
def test_bad_folders_get_one_clear_line(zoo_run, tmp_path, edit, error, message):
    folder = _copy_run(zoo_run, tmp_path)
    edit(folder)
    with pytest.raises(error, match=message):
        load_agent(folder, ENV)


def test_the_parameter_folder_is_found_by_its_files(zoo_run, tmp_path):
    """args.yml names the env; the sub-folder holding config.yml and vecnormalize.pkl is used whatever its name."""
    folder = _copy_run(zoo_run, tmp_path)
    (folder / ENV).rename(folder / "params")
    assert load_agent(folder, ENV).normalizer is not None


def test_normalize_settings_are_read_as_literals_only(tmp_path):
    p = tmp_path / "config.yml"
    assert config_normalizes({"normalize": True}, p) and not config_normalizes({}, p)
    assert not config_normalizes({"normalize": "dict(norm_obs=False, norm_reward=True)"}, p)
    assert config_normalizes({"normalize": "{'norm_obs': True}"}, p)
    assert config_normalizes({"normalize": {"norm_obs": True, "norm_reward": False}}, p)
    p.write_text(yaml.dump(_zoo_config()))
    assert read_config(p)["n_steps"] == 256


def test_a_hostile_vecnormalize_never_runs(zoo_run, tmp_path):
    folder = _copy_run(zoo_run, tmp_path)
    marker = tmp_path / "pwned"
    (folder / ENV / "vecnormalize.pkl").write_bytes(marker_pickle(marker))
    with pytest.raises(UntrustedAgentError, match=r"needs io\.open.*--trust-agent"):
        load_agent(folder, ENV)
    assert not marker.exists()
    # The payload is live: the opted-in loader does run it (and then finds no VecNormalize in it).
    with pytest.raises(AgentLoadError):
        load_agent(folder, ENV, trust=True)
    assert marker.exists()


def test_a_real_vecnormalize_with_a_hostile_attribute_is_refused(zoo_run, tmp_path):
    marker = tmp_path / "pwned"
    venv = zoo_run[2]
    venv.extra = WritesMarker(marker)  # VecNormalize.save pickles every attribute but the wrapped env
    try:
        path = tmp_path / "vecnormalize.pkl"
        venv.save(path)
    finally:
        del venv.extra
    with pytest.raises(UntrustedAgentError, match="io.open"):
        read_vecnormalize(path)
    assert not marker.exists()


def test_stand_ins_never_run_sb3_code_and_class_attributes_cannot_be_set(zoo_run, tmp_path, monkeypatch):
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    def ran(*_):
        raise AssertionError("SB3 code ran while reading an untrusted file")

    monkeypatch.setattr(VecNormalize, "__setstate__", ran)
    monkeypatch.setattr(VecNormalize, "__new__", ran)
    monkeypatch.setattr(RunningMeanStd, "__new__", ran)
    assert read_vecnormalize(zoo_run[0] / ENV / "vecnormalize.pkl").clip_obs == 5.0
    monkeypatch.undo()
    # BUILD applied to the stand-in class itself would set attributes on it for the whole process.
    raw = (b"\x80\x04\x8c.stable_baselines3.common.vec_env.vec_normalize\x8c\x0cVecNormalize\x93"
           b"}\x8c\x01x\x8c\x01y\x73b.")
    path = tmp_path / "vecnormalize.pkl"
    path.write_bytes(raw)
    with pytest.raises(UntrustedAgentError, match="setting attributes of the class"):
        read_vecnormalize(path)


@pytest.mark.parametrize("module,name", [("builtins", "open"), ("os", "system"), ("builtins", "getattr"),
                                         ("stable_baselines3.common.policies", "ActorCriticPolicy"),
                                         ("stable_baselines3.common.vec_env.vec_normalize", "VecEnvWrapper"),
                                         ("stable_baselines3.common.running_mean_std", "np"),
                                         ("torch.nn.modules.activation", "Tanh"), ("numpy", "load"),
                                         ("gymnasium.spaces", "np"), ("builtins", "bytes")])
def test_the_vecnormalize_allow_list_is_narrower_than_the_agents(module, name):
    from xrl_core.agents.vecnormalize import _resolve

    with pytest.raises(UntrustedAgentError):
        _resolve(module, name)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_vecnormalize_pickles_never_execute(tmp_path, data):
    marker = tmp_path / "pwned"
    path = tmp_path / "vecnormalize.pkl"
    path.write_bytes(data.draw(st.one_of(hostile_pickles(str(marker)), st.binary(max_size=200))))
    try:
        read_vecnormalize(path)
    except (AgentLoadError, UnsupportedSpaceError, SpaceMismatchError):
        pass
    assert not marker.exists()


def test_a_zoo_folder_through_the_cli(zoo_run, tmp_path, capsys):
    import json

    from xrl_core.cli.main import main
    from xrl_core.data.dataset import load_dataset

    folder, model, venv = zoo_run
    out = tmp_path / "d.parquet"
    assert main(["collect", "--env", ENV, "--agent", str(folder), "--episodes", "2", "--out", str(out), "--verify"]) == 0
    traj = load_dataset(out, env_id=ENV).trajectories[0]
    expected, _ = model.predict(venv.normalize_obs(traj.observations[:-1]), deterministic=True)
    assert np.array_equal(traj.actions, expected)  # the recorded actions are the normalized policy's
    capsys.readouterr()
    assert main(["rank", "--env", ENV, "--agent", str(folder), "--dataset", str(out), "--json"]) == 0
    ranked = json.loads(capsys.readouterr().out)
    assert len(ranked["trajectories"]) == 2
    assert main(["rank", "--env", "LunarLander-v3", "--agent", str(folder), "--dataset", str(out)]) == 2
    assert "pass --env Acrobot-v1" in capsys.readouterr().err


def test_the_env_from_the_folder_name_only_when_gymnasium_knows_it(zoo_run, tmp_path):
    src = zoo_run[0] / f"{ENV}.zip"
    for name, ok in (("upload_3", True), ("CartPole-v1_2", False)):
        folder = tmp_path / name
        folder.mkdir()
        shutil.copy(src, folder / "best_model.zip")
        if ok:
            assert load_agent(folder, ENV).path == folder / "best_model.zip"
        else:
            with pytest.raises(SpaceMismatchError, match="trained on CartPole-v1"):
                load_agent(folder, ENV)


def test_the_algorithm_of_a_zoo_folder_is_read_without_loading_it(zoo_run, tmp_path):
    """What the dashboard's sidebar asks to offer the Q-estimators: from the layout, else the model's JSON."""
    import shutil

    from xrl_core.agents.agent import algorithm_of

    folder, _, _ = zoo_run
    assert algorithm_of(folder, ENV) == "PPO"
    assert algorithm_of(folder / f"{ENV}.zip", ENV) == "PPO"
    elsewhere = tmp_path / "runs" / f"{ENV}_1"  # not under logs/<algo>/: the model's own data says PPO
    shutil.copytree(folder, elsewhere)
    assert algorithm_of(elsewhere, ENV) == "PPO"
