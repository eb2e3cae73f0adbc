"""Property tests of the Minari importer: a broken Minari dataset (truncated or missing files, missing keys,
wrong shapes, bad seeds, random bytes) is refused with a DatasetError, never another exception, never
accepted. Every dataset is written by the test; nothing is downloaded."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("minari")

from xrl_core.data.dataset import Dataset, load_dataset
from xrl_core.foundations.errors import DatasetError
from xrl_core.data.minari_io import EXPORT_FORMATS, export_minari, import_minari

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
REQUIRED_KEYS = ["observation_space", "action_space", "data_format", "minari_version", "total_episodes"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """One small valid export per storage format (3 Acrobot episodes of the bundled agent)."""
    from xrl_core.data.assets import bundled

    ds = load_dataset(bundled("Acrobot-v1").dataset("frozen"))
    ds = Dataset(ds.env_id, ds.trajectories[:3], kind=ds.kind)
    root = tmp_path_factory.mktemp("minari_fuzz")
    return {fmt: export_minari(ds, root / fmt, data_format=fmt) for fmt in EXPORT_FORMATS}


def _copy(exported, fmt, tmp_path):
    dst = tmp_path / "copy"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(exported[fmt], dst)
    return dst


def _files(root):
    return sorted(p for p in root.rglob("*") if p.is_file())


def test_the_fixture_imports(exported):
    for out in exported.values():
        assert len(import_minari(out)) == 3


@SETTINGS
@given(fmt=st.sampled_from(EXPORT_FORMATS), pick=st.integers(0, 10**6), frac=st.floats(0, 0.95),
       how=st.sampled_from(["truncate", "delete", "garbage"]), garbage=st.binary(min_size=0, max_size=300))
def test_truncated_missing_or_garbled_files_are_refused(exported, tmp_path, fmt, pick, frac, how, garbage):
    root = _copy(exported, fmt, tmp_path)
    files = _files(root)
    victim = files[pick % len(files)]
    if how == "truncate":
        data = victim.read_bytes()
        victim.write_bytes(data[: int(len(data) * frac)])
    elif how == "delete":
        victim.unlink()
    else:
        victim.write_bytes(garbage)
    with pytest.raises(DatasetError):
        import_minari(root)


@SETTINGS
@given(fmt=st.sampled_from(EXPORT_FORMATS), key=st.sampled_from(REQUIRED_KEYS))
def test_missing_metadata_keys_are_refused(exported, tmp_path, fmt, key):
    root = _copy(exported, fmt, tmp_path)
    meta_path = root / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    del meta[key]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError):
        import_minari(root)


@SETTINGS
@given(fmt=st.sampled_from(EXPORT_FORMATS), extra_dims=st.integers(-5, 5).filter(bool), n=st.integers(0, 9),
       which=st.sampled_from(["obs_shape", "action_n", "total_episodes", "action_box"]))
def test_wrong_shapes_are_refused(exported, tmp_path, fmt, extra_dims, n, which):
    root = _copy(exported, fmt, tmp_path)
    meta_path = root / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    if which == "obs_shape":
        d = max(1, 6 + extra_dims)
        meta["observation_space"] = json.dumps({"type": "Box", "dtype": "float32", "shape": [d],
                                                "low": [-1.0] * d, "high": [1.0] * d})
    elif which == "action_n":
        if n == 3:
            n = 4
        meta["action_space"] = json.dumps({"type": "Discrete", "dtype": "int64", "start": 0, "n": n or 1})
    elif which == "action_box":
        meta["action_space"] = json.dumps({"type": "Box", "dtype": "float32", "shape": [2], "low": [-1.0] * 2,
                                           "high": [1.0] * 2})
    else:
        meta["total_episodes"] = 3 + abs(extra_dims)  # claims episodes that are not there
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError):
        import_minari(root)


@SETTINGS
@given(seed=st.one_of(st.integers(max_value=-1), st.integers(min_value=2**63, max_value=2**70), st.text(max_size=5),
                      st.floats(allow_nan=True), st.booleans()))
def test_bad_seeds_are_refused(exported, tmp_path, seed):
    root = _copy(exported, "arrow", tmp_path)  # arrow keeps each episode's metadata as JSON, any value
    path = root / "data" / "1" / "metadata.json"
    meta = json.loads(path.read_text())
    meta["seed"] = seed
    path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError):
        import_minari(root)


@SETTINGS
@given(what=st.sampled_from(["observations", "actions", "rewards", "terminations", "truncations"]),
       shape=st.sampled_from(["drop_row", "add_column", "scalar", "strings", "missing"]))
def test_wrong_episode_arrays_are_refused(exported, tmp_path, what, shape):
    import h5py

    root = _copy(exported, "hdf5", tmp_path)
    with h5py.File(root / "data" / "main_data.hdf5", "a") as f:
        group = f["episode_1"]
        old = group[what][()]
        del group[what]
        if shape == "drop_row":
            group[what] = old[:-1]
        elif shape == "add_column":
            group[what] = np.stack([old, old], axis=-1)
        elif shape == "scalar":
            group[what] = old.reshape(-1)[0]
        elif shape == "strings":
            group[what] = np.array([b"x"] * len(old))
    with pytest.raises(DatasetError):
        import_minari(root)


@pytest.mark.parametrize("kind", ["external_link", "external_storage", "virtual_dataset"])
def test_hdf5_that_reaches_into_other_files_is_refused(exported, tmp_path, kind):
    """An uploaded HDF5 file must not make the server read another file (a secret here) by path."""
    import h5py

    secret = tmp_path / "secret.hdf5"
    with h5py.File(secret, "w") as f:
        f["x"] = np.arange(3)
    root = _copy(exported, "hdf5", tmp_path)
    with h5py.File(root / "data" / "main_data.hdf5", "a") as f:
        if kind == "external_link":
            f["episode_0/leak"] = h5py.ExternalLink(str(secret), "/x")
        elif kind == "external_storage":
            raw = tmp_path / "raw.bin"
            raw.write_bytes(np.arange(3, dtype="<i8").tobytes())
            f.create_dataset("episode_0/leak", shape=(3,), dtype="<i8", external=[(str(raw), 0, 24)])
        else:
            layout = h5py.VirtualLayout(shape=(3,), dtype="i8")
            layout[:] = h5py.VirtualSource(str(secret), "x", shape=(3,))
            f["episode_0"].create_virtual_dataset("leak", layout)
    with pytest.raises(DatasetError, match="other files"):
        import_minari(root)
