"""Zips a user uploads (an RL Zoo folder, a Minari dataset) are unpacked as hostile input: nothing lands
outside the target folder, no symlink, no bomb; and the env list and frames Bring your own relies on."""

from __future__ import annotations

import io
import stat
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xrl_core.explain import uploads
from xrl_core.foundations.errors import InvalidParameterError, NotRenderableError


def _zip(tmp_path, entries, name="u.zip"):
    """entries: (name, bytes) or (name, bytes, unix mode)."""
    path = tmp_path / name
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for entry in entries:
            info = zipfile.ZipInfo(entry[0])
            if len(entry) > 2:
                info.external_attr = entry[2] << 16
            zf.writestr(info, entry[1], compress_type=zipfile.ZIP_DEFLATED)
    return path


def test_a_folder_unpacks_and_its_single_top_folder_is_returned(tmp_path):
    z = _zip(tmp_path, [("run/CartPole-v1.zip", b"model"), ("run/CartPole-v1/config.yml", b"a: 1")])
    root = uploads.extract_zip(z, tmp_path / "out")
    assert root == tmp_path / "out" / "run"
    assert (root / "CartPole-v1.zip").read_bytes() == b"model" and (root / "CartPole-v1" / "config.yml").exists()
    flat = uploads.extract_zip(_zip(tmp_path, [("a.txt", b"1"), ("b/c.txt", b"2")], "f.zip"), tmp_path / "flat")
    assert flat == tmp_path / "flat"


@pytest.mark.parametrize("entries,message", [
    ([("../evil.txt", b"x")], "climbs out"),
    ([("a/../../evil.txt", b"x")], "climbs out"),
    ([("/etc/evil.txt", b"x")], "absolute"),
    ([("C:/evil.txt", b"x")], "absolute or Windows"),
    ([("a\\..\\evil.txt", b"x")], "Windows"),
    ([("link", b"/etc/passwd", stat.S_IFLNK | 0o777)], "symlink"),
    ([("fifo", b"", stat.S_IFIFO | 0o644)], "special file"),
    ([("a.txt", b"1"), ("A.txt", b"2")], "twice"),
    ([("dir/", b"")], "holds no files"),
    ([("/".join(["d"] * 20) + "/f", b"x")], "nests folders"),
])
def test_hostile_archives_are_refused_and_leave_nothing(tmp_path, entries, message):
    z = _zip(tmp_path, entries)
    with pytest.raises(InvalidParameterError, match=message):
        uploads.extract_zip(z, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not (tmp_path.parent / "evil.txt").exists()


def test_a_zip_bomb_is_stopped_on_the_bytes_inflated(tmp_path):
    z = _zip(tmp_path, [("big.bin", b"\0" * (3 * 1024 * 1024))])
    assert z.stat().st_size < 64 * 1024
    with pytest.raises(InvalidParameterError, match="inflates to more than"):
        uploads.extract_zip(z, tmp_path / "out", max_bytes=1024 * 1024)
    assert not (tmp_path / "out").exists()
    with pytest.raises(InvalidParameterError, match="entries"):
        uploads.extract_zip(_zip(tmp_path, [(f"f{i}", b"") for i in range(5)], "many.zip"), tmp_path / "o2", max_files=4)


def test_encrypted_members_and_non_zips_are_refused(tmp_path):
    z = _zip(tmp_path, [("a.txt", b"secret")])
    raw = bytearray(z.read_bytes())
    # Set the "encrypted" flag bit in the local and the central header.
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        i = raw.index(sig)
        raw[i + off] |= 0x1
    z.write_bytes(bytes(raw))
    with pytest.raises(InvalidParameterError, match="encrypted"):
        uploads.extract_zip(z, tmp_path / "out")
    (tmp_path / "n.zip").write_bytes(b"not a zip at all")
    with pytest.raises(InvalidParameterError, match="not a readable zip"):
        uploads.extract_zip(tmp_path / "n.zip", tmp_path / "out2")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(names=st.lists(st.text(alphabet="ab./\\:\0", min_size=1, max_size=12), min_size=1, max_size=5),
       cut=st.integers(0, 400))
def test_any_archive_lands_inside_its_folder_or_is_refused(tmp_path, names, cut):
    import shutil

    work = tmp_path / "w"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w") as zf:
        warnings.simplefilter("ignore")  # repeated names are part of the test
        for i, name in enumerate(names):
            zf.writestr(zipfile.ZipInfo(name), f"{i}".encode())
    data = buf.getvalue()
    (work / "u.zip").write_bytes(data[:cut] if cut < len(data) else data)
    dest = work / "out"
    try:
        uploads.extract_zip(work / "u.zip", dest)
    except InvalidParameterError:
        assert not dest.exists()
    else:
        inside = dest.resolve()
        for p in dest.rglob("*"):
            assert p.resolve().is_relative_to(inside) and not p.is_symlink()
    assert sorted(x.name for x in work.iterdir()) in (["u.zip"], ["out", "u.zip"])


def test_an_sb3_model_zip_is_told_from_a_zipped_folder(tmp_path):
    from xrl_core.data.assets import bundled

    assert uploads.is_sb3_model_zip(bundled("Acrobot-v1").agent)
    assert not uploads.is_sb3_model_zip(_zip(tmp_path, [("ppo/Acrobot-v1_1/Acrobot-v1.zip", b"m")], "z.zip"))
    assert not uploads.is_sb3_model_zip(_zip(tmp_path, [("Acrobot-v1.zip", b"m"), ("config.yml", b"")], "y.zip"))
    assert uploads.is_sb3_model_zip(_zip(tmp_path, [("hello.txt", b"not an agent")], "x.zip"))  # refused as a model


def test_content_sha256_of_a_folder_follows_its_files(tmp_path):
    from xrl_core.foundations.io import content_sha256

    (tmp_path / "d" / "sub").mkdir(parents=True)
    (tmp_path / "d" / "sub" / "a").write_bytes(b"1")
    first = content_sha256(tmp_path / "d")
    (tmp_path / "d" / "sub" / "a").write_bytes(b"2")
    assert content_sha256(tmp_path / "d") != first
    (tmp_path / "f").write_bytes(b"x")
    import hashlib

    assert content_sha256(tmp_path / "f") == hashlib.sha256(b"x").hexdigest()


def test_the_env_list_offers_what_xrl_handles_and_nothing_else(tmp_path, monkeypatch):
    from xrl_core.envs import catalog as env_catalog
    from xrl_core.envs.catalog import pickable_env_ids
    from xrl_core.envs.spec import ENVS

    monkeypatch.setattr(env_catalog, "_CHECKED", {})  # look at every env again, here
    monkeypatch.chdir(tmp_path)
    ids = pickable_env_ids()
    assert list(tmp_path.iterdir()) == []  # making the envs left no file (MuJoCo's MUJOCO_LOG.TXT) behind
    assert ids[: len(ENVS.names())] == list(ENVS.names())
    for wanted in ("CartPole-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1", "BipedalWalker-v3"):
        assert wanted in ids
    for refused in ("FrozenLake-v1", "Taxi-v4", "Blackjack-v1", "CarRacing-v3"):  # Discrete or image observations
        assert refused not in ids
    assert len(ids) == len(set(ids))


@pytest.mark.parametrize("image,shape", [
    (np.zeros((4, 6, 3), np.uint8), (4, 6, 3)),
    (np.full((4, 6, 4), 7, np.uint8), (4, 6, 3)),
    (np.full((4, 6), 9, np.uint8), (4, 6, 3)),
    (np.full((4, 6, 3), 0.5, np.float32), (4, 6, 3)),
])
def test_frames_of_any_rgb_array_env_become_rgb(image, shape):
    from xrl_core.render.frames import as_rgb_frame

    frame = as_rgb_frame(image, "X-v0")
    assert frame.shape == shape and frame.dtype == np.uint8
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        assert frame is image or np.shares_memory(frame, image)  # the bundled envs' frames pass unchanged
    with pytest.raises(NotRenderableError, match="no frame"):
        as_rgb_frame(None, "X-v0")
    with pytest.raises(NotRenderableError, match="height x width x 3"):
        as_rgb_frame(np.zeros((4, 6, 2), np.uint8), "X-v0")


def test_a_gymnasium_env_s_frames_render(tmp_path):
    """CartPole (not a bundled env) renders through the same replay as the bundled ones."""
    import gymnasium as gym

    from xrl_core.render.frames import as_rgb_frame

    env = gym.make("CartPole-v1", render_mode="rgb_array")
    env.reset(seed=0)
    frame = as_rgb_frame(env.render(), "CartPole-v1")
    env.close()
    assert frame.shape == (400, 600, 3) and frame.std() > 0
