"""Deeply nested JSON wherever xrl reads metadata from a file (issue 30): the Parquet dataset's ``xrl``
metadata, a fidelity record file's, a Minari ``metadata.json``, its ``env_spec`` and space strings, each
episode's ``xrl`` entry and (arrow storage) each episode's ``metadata.json``. Every place x every depth
over the bound is one DatasetError line, never a RecursionError; depths within the bound still load.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from xrl_core.foundations import bounded_json
from xrl_core.data.dataset import Dataset, load_dataset, read_episode_facts, save_dataset
from xrl_core.data.dataset.stream import DatasetStream
from xrl_core.foundations.errors import DatasetError
from xrl_core.data.trajectory import Trajectory

OVER = [bounded_json.MAX_DEPTH + 1, 200, 5_000, 200_000]  # 5,000 and up: a RecursionError in json.loads
SHAPES = ["list", "dict", "mixed"]


def deep(depth: int, shape: str) -> str:
    """JSON text nesting ``depth`` levels: lists, objects or both in turn."""
    if shape == "list":
        return "[" * depth + "1" + "]" * depth
    if shape == "dict":
        return '{"a":' * depth + "1" + "}" * depth
    half = depth // 2
    return '{"a":[' * half + ("[1]" if depth % 2 else "1") + "]}" * half


def within(text: str, placeholder: str, value: str) -> str:
    return text.replace(json.dumps(placeholder), value)


# -- the scanner itself ----------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("depth", [0, 1, 2, 17, 64, 65, 1000])
def test_the_depth_is_counted_as_json_nests(depth, shape):
    text = deep(depth, shape)
    assert bounded_json.nesting_depth(text) == depth == bounded_json.nesting_depth(text.encode())
    assert bounded_json.nesting_depth(json.dumps({"s": "[[[{{{" * depth, "t": 'a"\\"[['})) == 1  # strings don't count


def test_the_size_bound_and_the_depth_bound_raise_value_errors():
    with pytest.raises(bounded_json.JSONBoundError, match="more than the 10 allowed"):
        bounded_json.loads("[" + "1," * 10 + "1]", max_bytes=10)
    with pytest.raises(ValueError, match="nests 3 levels deep"):
        bounded_json.loads("[[[1]]]", max_depth=2)
    assert bounded_json.loads("[[[1]]]", max_depth=3) == [[[1]]]


# -- Parquet: the dataset's metadata and a fidelity record file's ------------------------------------
def _dataset_file(tmp_path):
    rng = np.random.default_rng(0)
    traj = Trajectory(episode_id=0, seed=1, observations=rng.uniform(-1, 1, (4, 6)).astype(np.float32),
                      actions=np.array([0, 1, 2]), rewards=np.array([-1.0, -1.0, -1.0]), terminated=False,
                      truncated=True)
    return save_dataset(Dataset("Acrobot-v1", [traj], extra={"note": "PLACE"}), tmp_path / "base.parquet")


def _with_metadata(src, dst, key: bytes, text: str):
    table = pq.read_table(src)
    pq.write_table(table.replace_schema_metadata({key: text.encode()}), dst)
    return dst


def _parquet_meta(tmp_path, where: str, value: str):
    base = _dataset_file(tmp_path)
    meta = json.loads(pq.read_schema(base).metadata[b"xrl"])
    if where == "whole":
        text = value
    else:
        meta["extra"] = {"note": "PLACE"} if where == "extra" else meta["extra"]
        meta["checkpoints"] = "PLACE" if where == "checkpoints" else meta.get("checkpoints")
        text = within(json.dumps(meta), "PLACE", value)
    return _with_metadata(base, tmp_path / "d.parquet", b"xrl", text)


PARQUET_PLACES = ["whole", "extra", "checkpoints"]
PARQUET_READERS = {"load_dataset": load_dataset, "read_episode_facts": read_episode_facts,
                   "stream": lambda p: DatasetStream(p).validate()}


@pytest.mark.parametrize("reader", sorted(PARQUET_READERS))
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("depth", OVER)
@pytest.mark.parametrize("where", PARQUET_PLACES)
def test_deep_parquet_metadata_is_one_refusal(tmp_path, where, depth, shape, reader):
    path = _parquet_meta(tmp_path, where, deep(depth, shape))
    with pytest.raises(DatasetError, match="nests .* levels deep") as exc:
        PARQUET_READERS[reader](path)
    assert "\n" not in str(exc.value)


def test_metadata_within_the_bound_still_loads(tmp_path):
    # The dataset's metadata object is one level, extra a second: 62 more fill the bound exactly.
    path = _parquet_meta(tmp_path, "extra", deep(bounded_json.MAX_DEPTH - 2, "mixed"))
    assert load_dataset(path).total_steps == 3


@pytest.mark.parametrize("depth", OVER)
def test_deep_fidelity_record_metadata_is_one_refusal(tmp_path, depth):
    from xrl_core.explain.fidelity import read_records

    path = _with_metadata(_dataset_file(tmp_path), tmp_path / "records.parquet", b"xrl_fidelity",
                          '{"config": ' + deep(depth, "mixed") + "}")
    with pytest.raises(DatasetError, match="nests .* levels deep"):
        read_records(path)


@pytest.mark.parametrize("depth", [200_000])
@pytest.mark.parametrize("argv", [["info"], ["rank", "--env", "Acrobot-v1", "--q-estimator", "tabular", "--dataset"]])
def test_the_cli_says_one_line(tmp_path, capsys, argv, depth):
    from xrl_core.cli.main import main

    path = _parquet_meta(tmp_path, "extra", deep(depth, "list"))
    assert main([*argv, str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "levels deep" in err[0], err


# -- Minari: metadata.json, env_spec, the spaces, each episode's metadata ----------------------------
@pytest.fixture(autouse=True)
def _local_minari_store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari_store"))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A small Minari dataset of each storage, written once; tests copy it."""
    pytest.importorskip("minari")
    from xrl_core.data.minari_io import export_minari

    root = tmp_path_factory.mktemp("minari_src")
    rng = np.random.default_rng(0)
    trajs = [Trajectory(episode_id=i, seed=i, observations=rng.uniform(-1, 1, (4, 6)).astype(np.float32),
                        actions=np.array([0, 1, 2]), rewards=np.full(3, -1.0), terminated=False, truncated=True)
             for i in range(2)]
    ds = Dataset("Acrobot-v1", trajs, extra={"note": "x"})
    return {fmt: export_minari(ds, root / fmt, data_format=fmt) for fmt in ("hdf5", "arrow")}


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _edit_metadata(folder, edit) -> None:
    path = folder / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    path.write_text(edit(meta))


def _minari_case(folder, where: str, value: str, fmt: str) -> None:
    data = folder / "data"
    if where == "metadata_whole":
        (data / "metadata.json").write_text(value)
    elif where == "metadata_extra":
        _edit_metadata(folder, lambda m: within(json.dumps({**m, "xrl": {**m["xrl"], "extra": "PLACE"}}), "PLACE", value))
    elif where in ("env_spec", "observation_space", "action_space"):
        _edit_metadata(folder, lambda m: json.dumps({**m, where: value}))
    elif where == "env_spec_kwargs":
        def edit(m):
            spec = json.loads(m["env_spec"])
            spec["kwargs"] = "PLACE"
            return json.dumps({**m, "env_spec": within(json.dumps(spec), "PLACE", value)})
        _edit_metadata(folder, edit)
    elif where == "episode_xrl":
        if fmt == "hdf5":
            import h5py

            with h5py.File(data / "main_data.hdf5", "a") as f:
                f["episode_0"].attrs["xrl"] = value
        else:
            path = data / "0" / "metadata.json"
            meta = json.loads(path.read_text())
            path.write_text(json.dumps({**meta, "xrl": value}))
    elif where == "episode_metadata_file":
        (data / "1" / "metadata.json").write_text(value)
    else:
        raise AssertionError(where)


MINARI_PLACES = [("hdf5", w) for w in ("metadata_whole", "metadata_extra", "env_spec", "env_spec_kwargs",
                                        "observation_space", "action_space", "episode_xrl")] + [
    ("arrow", w) for w in ("metadata_whole", "env_spec", "episode_xrl", "episode_metadata_file")]


@pytest.mark.parametrize("depth", OVER)
@pytest.mark.parametrize(("fmt", "where"), MINARI_PLACES, ids=[f"{f}-{w}" for f, w in MINARI_PLACES])
def test_deep_minari_metadata_is_one_refusal(tmp_path, exported, fmt, where, depth):
    from xrl_core.data.minari_io import import_minari

    folder = _copy(exported[fmt], tmp_path / "ds")
    _minari_case(folder, where, deep(depth, "mixed"), fmt)
    with pytest.raises(DatasetError, match="nests .* levels deep") as exc:
        import_minari(folder)
    assert "\n" not in str(exc.value)


def test_the_minari_generator_reaches_every_place_metadata_json_is_read(exported):
    """Every json.loads of minari_io, and Minari's own json.load of what it reads for xrl, has a case above."""
    import inspect

    from xrl_core.data import minari_io

    source = inspect.getsource(minari_io)
    assert "json.loads(" not in source.replace("bounded_json.loads(", "").replace("json.loads(json.dumps(", "")
    assert {w for _, w in MINARI_PLACES} >= {"metadata_whole", "env_spec", "observation_space", "action_space",
                                             "episode_xrl", "episode_metadata_file"}


def test_minari_import_on_the_cli_says_one_line(tmp_path, exported, capsys):
    from xrl_core.cli.main import main

    folder = _copy(exported["hdf5"], tmp_path / "ds")
    _minari_case(folder, "env_spec", deep(100_000, "dict"), "hdf5")
    assert main(["import-minari", str(folder), "--out", str(tmp_path / "out.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "env_spec" in err[0], err
    assert not (tmp_path / "out.parquet").exists()
