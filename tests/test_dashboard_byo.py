"""Bring your own, the open paths (AppTest): any Gymnasium env from a searchable list, a zipped Minari
dataset, a zipped RL Zoo folder; every bad upload is one error box, never a traceback."""

from __future__ import annotations

import importlib.util
import io
import stat
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("streamlit")
pytest.importorskip("minari")
from test_dashboard import app, errors, goto, ok, text

from xrl_core.data.dataset import Dataset, load_dataset

HAS_ZOO = importlib.util.find_spec("xrl_core.agents.zoo") is not None  # RL Zoo folders (the agents' branch)


@pytest.fixture
def lander_assets(tiny_assets, monkeypatch):
    root = tiny_assets("LunarLander-v3")
    monkeypatch.setenv("XRL_ASSETS", str(root))
    return root / "LunarLander-v3"


@pytest.fixture(autouse=True)
def _restore_main_module():
    """AppTest installs the app as ``__main__``; put the real one back for later tests' worker processes."""
    import sys

    main = sys.modules.get("__main__")
    yield
    sys.modules["__main__"] = main


def _zip_folder(folder: Path, top: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"{top}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


def _minari_zip(tmp_path, source: Path, seedless: int | None = None, data_format: str = "hdf5") -> bytes:
    from xrl_core.data.minari_io import export_minari

    ds = load_dataset(source)
    if seedless is not None:
        trajs = list(ds.trajectories)
        trajs[seedless] = replace(trajs[seedless], seed=None)
        ds = Dataset(ds.env_id, trajs, kind=ds.kind, agent_sha256=ds.agent_sha256)
    out = export_minari(ds, tmp_path / f"minari-{data_format}-{seedless}", data_format=data_format)
    return _zip_folder(out, "frozen-v0")


def test_the_env_picker_lists_any_gymnasium_env_xrl_handles(lander_assets):
    at = ok(goto(app().run(), "bring_your_own"))
    picker = at.selectbox(key="byo_env")
    assert picker.value == "LunarLander-v3"  # the sidebar's env
    for env_id in ("CartPole-v1", "Pendulum-v1", "MountainCarContinuous-v0", "BipedalWalker-v3"):
        assert env_id in picker.options
    assert "FrozenLake-v1" not in picker.options


def test_a_zipped_minari_dataset_is_imported_and_explained(lander_assets, tmp_path):
    at = ok(goto(app().run(), "bring_your_own"))
    data = _minari_zip(tmp_path, lander_assets / "frozen.parquet")
    at.file_uploader(key="byo_dataset").upload("frozen-minari.zip", data, "application/zip")
    at.run()
    ok(at).button(key="byo_use_dataset").click().run()
    ok(at)
    assert at.radio(key="dataset_source").value == "own"
    at = ok(goto(at, "ranking"))
    assert len(at.dataframe[0].value) == 4  # tiny_run's frozen episodes, through Minari and back


def test_a_minari_episode_without_a_seed_is_ranked_and_said_not_to_replay(lander_assets, tmp_path):
    at = ok(goto(app().run(), "bring_your_own"))
    data = _minari_zip(tmp_path, lander_assets / "frozen.parquet", seedless=1, data_format="arrow")
    at.file_uploader(key="byo_dataset").upload("seedless.zip", data, "application/zip")
    at.run()
    assert "1 of its 4 episodes carries no reset seed" in text(ok(at))


def _hostile_zip(entries) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, body, *mode in entries:
            info = zipfile.ZipInfo(name)
            if mode:
                info.external_attr = mode[0] << 16
            zf.writestr(info, body)
    return buf.getvalue()


@pytest.mark.parametrize("key,name,make,message", [
    ("byo_dataset", "slip.zip", lambda _: _hostile_zip([("../../evil.txt", b"x")]), "climbs out of the folder"),
    ("byo_dataset", "link.zip", lambda _: _hostile_zip([("d/data/metadata.json", b"/etc/passwd", stat.S_IFLNK | 0o777)]),
     "symlink"),
    ("byo_dataset", "empty.zip", lambda _: _hostile_zip([("notes/readme.txt", b"hello")]), "holds no Minari dataset"),
    ("byo_dataset", "broken.zip", lambda _: b"PK\x03\x04 truncated", "not a readable zip"),
    ("byo_dataset", "acrobot.zip", "acrobot", "choose Acrobot-v1 above"),
    ("byo_dataset", "corrupt.zip", "corrupt", "corrupt"),
    ("byo_agent", "acrobot-agent.zip", "acrobot_agent", "acrobot-agent.zip"),  # named as uploaded, not its server path
    ("byo_agent", "zoo-slip.zip", lambda _: _hostile_zip([("run/LunarLander-v3.zip", b"m"), ("run/../../x", b"x")]),
     "climbs out of the folder"),
    ("byo_agent", "zoo-link.zip", lambda _: _hostile_zip([("run/LunarLander-v3.zip", b"m"),
                                                          ("run/vecnormalize.pkl", b"/etc/passwd", stat.S_IFLNK | 0o777)]),
     "symlink"),
])
def test_bad_uploads_are_one_error_each(lander_assets, tiny_assets, tmp_path, key, name, make, message):
    if make == "acrobot":
        data = _minari_zip(tmp_path, tiny_assets("Acrobot-v1") / "Acrobot-v1" / "frozen.parquet")
    elif make == "acrobot_agent":
        data = (tiny_assets("Acrobot-v1") / "Acrobot-v1" / "agent.zip").read_bytes()
    elif make == "corrupt":
        import h5py

        from xrl_core.data.minari_io import export_minari

        out = export_minari(load_dataset(lander_assets / "frozen.parquet"), tmp_path / "c")
        with h5py.File(out / "data" / "main_data.hdf5", "a") as f:
            del f["episode_1/actions"]
        data = _zip_folder(out, "c")
    else:
        data = make(None)
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key=key).upload(name, data, "application/zip")
    found = errors(at.run())
    assert len(found) == 1 and message in found[0], found
    assert "\n" not in found[0] and "/tmp/" not in found[0]  # one line, the name as uploaded


@pytest.mark.skipif(not HAS_ZOO, reason="RL Zoo folders are read by xrl_core.agents.zoo (the agents' branch)")
def test_a_zipped_rl_zoo_folder_loads_and_collects(lander_assets, tmp_path):
    folder = tmp_path / "ppo" / "LunarLander-v3_1"
    (folder / "LunarLander-v3").mkdir(parents=True)
    (folder / "LunarLander-v3.zip").write_bytes((lander_assets / "agent.zip").read_bytes())
    (folder / "LunarLander-v3" / "config.yml").write_text("!!python/object/apply:collections.OrderedDict\n- []\n")
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_agent").upload("zoo.zip", _zip_folder(folder, "LunarLander-v3_1"), "application/zip")
    at.run()
    assert any("PPO agent" in s.value for s in ok(at).success)
    at.number_input(key="byo_episodes").set_value(2).run()
    at.button(key="byo_collect").click().run()
    assert ok(at).radio(key="dataset_source").value == "own"


def test_an_env_without_a_bundled_agent_asks_for_one(lander_assets):
    from xrl_core.envs.spec import get_env_spec
    from xrl_core.foundations.errors import XRLError

    at = ok(goto(app().run(), "bring_your_own"))
    at.selectbox(key="byo_env").set_value("CartPole-v1").run()
    try:
        get_env_spec("CartPole-v1")
    except XRLError:  # this xrl derives no specs: the page says so in one line
        found = errors(at)
        assert len(found) == 1 and "CartPole-v1" in found[0]
        return
    ok(at)
    assert "There is no bundled agent for CartPole-v1" in text(at)
    assert "CartPole-v1" in at.file_uploader(key="byo_agent").label


def test_counterfactuals_on_an_episode_without_a_seed_are_one_clear_error(lander_assets, tmp_path):
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_dataset").upload("seedless.zip", _minari_zip(tmp_path, lander_assets / "frozen.parquet",
                                                                           seedless=1), "application/zip")
    at.run()
    ok(at).button(key="byo_use_dataset").click().run()
    seedless = load_dataset(lander_assets / "frozen.parquet").trajectories[1].episode_id
    at.session_state["chosen_episode"] = seedless
    at = ok(goto(ok(at), "counterfactuals"))
    at.button(key="cf_generate").click().run()
    found = errors(at)
    assert len(found) == 1 and f"episode {seedless} has no recorded reset seed" in found[0], found
    assert not at.get("video")


def test_the_pages_of_an_episode_without_a_seed_show_its_numbers_and_say_why_there_is_no_frame(lander_assets, tmp_path):
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_dataset").upload("seedless.zip", _minari_zip(tmp_path, lander_assets / "frozen.parquet",
                                                                           seedless=1), "application/zip")
    at.run()
    ok(at).button(key="byo_use_dataset").click().run()
    at.session_state["chosen_episode"] = load_dataset(lander_assets / "frozen.parquet").trajectories[1].episode_id
    for page in ("trajectory", "overview", "ranking", "guided"):
        goto(at, page)
        assert not at.exception, (page, [e.value for e in at.exception])
        for message in errors(at):
            assert "no recorded reset seed" in message, (page, message)


def test_an_env_xrl_derives_from_upload_to_counterfactual_video(lander_assets, tmp_path):
    """CartPole (no bundled assets): pick it, upload a tiny PPO made here, collect, branch; the video renders."""
    from xrl_core.envs.spec import get_env_spec
    from xrl_core.foundations.errors import XRLError

    try:
        get_env_spec("CartPole-v1")
    except XRLError:
        pytest.skip("this xrl derives no spec for CartPole-v1 (the derived-env registry)")
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "CartPole-v1", n_steps=256, n_epochs=1, seed=0).learn(256).save(tmp_path / "cartpole.zip")
    at = ok(goto(app().run(), "bring_your_own"))
    at.selectbox(key="byo_env").set_value("CartPole-v1").run()
    at.file_uploader(key="byo_agent").upload("cartpole.zip", (tmp_path / "cartpole.zip").read_bytes(), "application/zip")
    at.run()
    assert any("PPO agent for CartPole-v1" in s.value for s in ok(at).success)
    at.number_input(key="byo_episodes").set_value(3).run()
    at.button(key="byo_collect").click().run()
    assert ok(at).selectbox(key="env").value == "CartPole-v1"
    assert at.radio(key="dataset_source").options == ["Your own (from Bring your own)"]
    at = ok(goto(at, "counterfactuals"))
    at.button(key="cf_generate").click().run()
    assert len(ok(at).get("video")) == 1
    # The guided demo's one line reads right with a single alternative (two actions), not "1 of 1 other choices".
    at = ok(goto(at, "guided"))
    line = next(i.value for i in at.info if "At its most decisive moment" in i.value)
    assert ("the one other choice" in line or "forcing **" in line) and "of 1 other" not in line, line
    assert "of the 1 other" not in line, line
