"""Hostile dataset files (issue 30): every column of a valid file rewritten with every wrong Arrow type,
nesting and value, each refused whole with one DatasetError naming the column, never another exception
and never a coerced value (0.7 -> action 0, "False" -> True, "12" -> 12).

The cases are generated: column x (leaf type, nesting, value), on a discrete and a continuous env,
through every reader (whole file, episode facts, stream, ``xrl info``). Then the bounds: lengths over
the env's time limit, rewards and returns whose sums overflow.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from xrl_core.data.dataset import Dataset, load_dataset, read_episode_facts, save_dataset
from xrl_core.data.dataset.checks import REWARD_LIMIT
from xrl_core.data.dataset.stream import DatasetStream
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import DatasetError
from xrl_core.data.trajectory import Trajectory

ENVS = {"Acrobot-v1": (6, False), "LunarLanderContinuous-v3": (8, True)}

# What each column holds: its nesting depth and the kind of its leaves (as the schema says).
KINDS = {"episode_id": (0, "int"), "seed": (0, "int"), "observations": (2, "float"), "rewards": (1, "float"),
         "terminated": (0, "bool"), "truncated": (0, "bool"), "return": (0, "float"), "length": (0, "int"),
         "collected_at_timestep": (0, "int"), "policy": (0, "string"), "checkpoint_ids": (1, "int"),
         "checkpoint_starts": (1, "int")}


def kinds(continuous: bool) -> dict:
    return {**KINDS, "actions": (2, "float") if continuous else (1, "int")}


# Leaf types of a wrong kind: (label, kind, Arrow type, value of a leaf v). Floats carry 0.7, so a
# coercing reader would read 0 or 1 where an integer is due.
LEAVES = [
    ("int64", "int", pa.int64(), lambda v: int(_num(v))),
    ("uint8", "int", pa.uint8(), lambda v: int(abs(_num(v))) % 200),
    ("float64", "float", pa.float64(), lambda v: _num(v) + 0.7),
    ("float32_whole", "float", pa.float32(), lambda v: float(int(_num(v)))),
    ("bool", "bool", pa.bool_(), lambda v: bool(v)),
    ("string", "string", pa.string(), lambda v: str(v)),
    ("string_false", "string", pa.string(), lambda v: "False"),
    ("large_string", "string", pa.large_string(), lambda v: str(v)),
    ("binary", "binary", pa.binary(), lambda v: str(v).encode()),
    ("null", "null", pa.null(), lambda v: None),
]


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) else float(len(str(v)))


def _map(value, depth: int, fn):
    if value is None:
        return None
    return fn(value) if depth == 0 else [_map(v, depth - 1, fn) for v in value]


def _typed(leaf: pa.DataType, depth: int) -> pa.DataType:
    for _ in range(depth):
        leaf = pa.list_(leaf)
    return leaf


def _leaf0(value, depth: int):
    while depth and isinstance(value, list):
        value, depth = (value[0] if value else 0), depth - 1
    return value


def type_cases(continuous: bool):
    """(column, label, builder(column values) -> Arrow array) of every wrong type of every column."""
    out = []
    for name, (depth, kind) in kinds(continuous).items():
        for label, leaf_kind, leaf_type, fn in LEAVES:
            if leaf_kind == kind or (leaf_kind == "null" and name == "policy"):
                continue  # the column's own kind (another width of it is fine), or a policy never recorded
            out.append((name, f"leaf-{label}", lambda vals, d=depth, t=leaf_type, f=fn:
                        pa.array([_map(v, d, f) for v in vals], type=_typed(t, d))))
        # One level too deep, one too shallow (a list where a number is due, a number where a list is).
        out.append((name, "deeper", lambda vals, d=depth: pa.array([[v] for v in vals])))
        if depth:
            out.append((name, "shallower", lambda vals, d=depth: pa.array([_leaf0(v, 1) for v in vals])))
        out.append((name, "struct", lambda vals: pa.array([{"a": 1} for _ in vals])))
    return out


def _at_one(vals, depth: int, bad, where: int):
    """``vals`` with the ``where``-th leaf (in order, over all rows) replaced by ``bad``."""
    count = [0]

    def walk(v, d):
        if d == 0:
            count[0] += 1
            return bad if count[0] - 1 == where else v
        return [walk(x, d - 1) for x in v]

    out = [walk(v, depth) for v in vals]
    if count[0] and where >= count[0]:
        return _at_one(vals, depth, bad, where % count[0])
    return out


def value_cases(continuous: bool, n_actions: int):
    """(column, label, builder) of right-typed columns holding a value no episode may: nulls, integers
    beyond int64, non-finite or overflowing floats, discrete actions outside the action space."""
    out = []
    for name, (depth, kind) in kinds(continuous).items():
        if name in ("checkpoint_ids", "checkpoint_starts"):
            leaf_ok = False  # empty lists in the base file: lists with a bad value are built whole below
        else:
            leaf_ok = True
        bads = []
        if name != "policy":
            bads.append(("null", None, {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}[kind]))
        if kind == "int":
            bads.append(("uint64-max", 2**64 - 1, pa.uint64()))
        if kind == "float":
            bads += [(label, v, pa.float64()) for label, v in
                     (("nan", float("nan")), ("inf", float("inf")), ("-inf", float("-inf")), ("1e308", 1e308))]
        if name == "actions" and not continuous:
            bads += [(label, v, pa.int64()) for label, v in (("-1", -1), ("n", n_actions), ("2**62", 2**62))]
        for label, bad, leaf_type in bads:
            for where in (0, 7):
                if leaf_ok:
                    out.append((name, f"value-{label}-at{where}", lambda vals, d=depth, b=bad, t=leaf_type, w=where:
                                pa.array(_at_one(vals, d, b, w), type=_typed(t, d))))
                elif depth == 1 and bad is not None:
                    out.append((name, f"value-{label}-at{where}", lambda vals, b=bad, t=leaf_type:
                                pa.array([[b]] + [[] for _ in vals[1:]], type=pa.list_(t))))
    return out


def _dataset(env_id: str) -> Dataset:
    obs_dim, continuous = ENVS[env_id]
    rng = np.random.default_rng(0)
    trajs = []
    for i, T in enumerate([3, 5, 2]):
        actions = rng.uniform(-1, 1, (T, 2)).astype(np.float32) if continuous else rng.integers(0, 3, T)
        trajs.append(Trajectory(episode_id=10 + i, seed=100 + i, observations=rng.uniform(-1, 1, (T + 1, obs_dim)).astype(
            np.float32), actions=actions, rewards=rng.normal(size=T), terminated=bool(i % 2), truncated=not i % 2,
            collected_at_timestep=50 * i, policy="stochastic"))
    return Dataset(env_id, trajs, kind="collected")


@pytest.fixture(scope="module")
def base_tables(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile_base")
    out = {}
    for env_id in ENVS:
        path = save_dataset(_dataset(env_id), root / f"{env_id}.parquet")
        out[env_id] = pq.read_table(path)
    return out


def _rewrite(table: pa.Table, name: str, build, path) -> None:
    arr = build(table.column(name).to_pylist())
    table = table.set_column(table.column_names.index(name), name, arr)
    pq.write_table(table, path)


def _all_readers_refuse(path, env_id: str) -> list[str]:
    """The one-line messages of every reader, each of which must raise DatasetError (nothing else, never accept)."""
    messages = []
    with pytest.raises(DatasetError) as exc:
        load_dataset(path)
    messages.append(str(exc.value))
    with pytest.raises(DatasetError) as exc:
        DatasetStream(path, chunk_episodes=2).validate()
    messages.append(str(exc.value))
    return messages


CASES = [(env_id, *case) for env_id, (_, continuous) in ENVS.items()
         for case in type_cases(continuous) + value_cases(continuous, 3)]


@pytest.mark.parametrize(("env_id", "column", "label", "build"), CASES,
                         ids=[f"{e.split('-')[0]}-{c}-{lab}" for e, c, lab, _ in CASES])
def test_a_column_of_a_wrong_type_or_value_is_refused_whole(tmp_path, base_tables, env_id, column, label, build):
    path = tmp_path / "hostile.parquet"
    _rewrite(base_tables[env_id], column, build, path)
    messages = _all_readers_refuse(path, env_id)
    for message in messages:
        assert "\n" not in message
        if label.startswith(("leaf-", "deeper", "shallower", "struct")):
            assert repr(column) in message and "xrl collect" in message, message  # names the column and the fix
    # The facts reader checks every column's type but reads the scalar columns' values only.
    if not label.startswith("value-") or KINDS.get(column, (1,))[0] == 0:
        with pytest.raises(DatasetError):
            read_episode_facts(path)
    else:
        try:
            read_episode_facts(path)
        except DatasetError:
            pass


def test_the_generators_cover_every_column_and_enough_cases():
    for _, continuous in ENVS.values():
        covered = {c for c, _, _ in type_cases(continuous)} | {c for c, _, _ in value_cases(continuous, 3)}
        assert covered == set(kinds(continuous))
    assert len(CASES) >= 300


@pytest.mark.parametrize("env_id", sorted(ENVS))
@pytest.mark.parametrize("width", ["int32", "uint16", "float32"])
def test_another_width_of_the_right_kind_still_loads(tmp_path, base_tables, env_id, width):
    """The type check refuses kinds, not widths: an int32 length or a float32 return loads as before."""
    table = base_tables[env_id]
    name = {"int32": "length", "uint16": "episode_id", "float32": "rewards"}[width]
    arr = table.column(name)
    target = {"int32": pa.int32(), "uint16": pa.uint16(), "float32": pa.list_(pa.float32())}[width]
    table = table.set_column(table.column_names.index(name), name, arr.cast(target))
    pq.write_table(table, tmp_path / "d.parquet")
    ds = load_dataset(tmp_path / "d.parquet", env_id)
    assert len(ds) == 3
    assert read_episode_facts(tmp_path / "d.parquet").total_steps == ds.total_steps


@pytest.mark.parametrize("column", ["seed", "episode_id", "length", "terminated", "actions", "return"])
def test_the_cli_says_one_line_naming_the_column(tmp_path, base_tables, capsys, column):
    from xrl_core.cli.main import main

    build = {"seed": lambda v: pa.array([str(x) for x in v]), "episode_id": lambda v: pa.array([None] * len(v), pa.int64()),
             "length": lambda v: pa.array([float(x) for x in v]), "terminated": lambda v: pa.array(["False"] * len(v)),
             "actions": lambda v: pa.array([[a + 0.7 for a in x] for x in v]),
             "return": lambda v: pa.array([str(x) for x in v])}[column]
    _rewrite(base_tables["Acrobot-v1"], column, build, tmp_path / "d.parquet")
    path = str(tmp_path / "d.parquet")
    rank = ["rank", "--env", "Acrobot-v1", "--dataset", path, "--q-estimator", "tabular"]
    for argv in (["info", path], rank, [*rank, "--stream"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and repr(column) in err[0], err


# -- the time limit and overflowing sums -----------------------------------------------------------
def _one_episode(env_id: str, T: int, reward: float = -1.0, episodes: int = 1) -> Dataset:
    """``episodes`` episodes of ``T`` steps, each step rewarded ``reward``."""
    obs_dim, continuous = ENVS[env_id]
    actions = np.zeros((T, 2), np.float32) if continuous else np.zeros(T, np.int64)
    return Dataset(env_id, [Trajectory(episode_id=i, seed=i, observations=np.zeros((T + 1, obs_dim), np.float32),
                                       actions=actions, rewards=np.full(T, reward), terminated=False, truncated=True)
                            for i in range(episodes)])


@pytest.mark.parametrize("env_id", sorted(ENVS))
@pytest.mark.parametrize("over", [0, 1, 7, 100])
def test_episodes_longer_than_the_time_limit_are_refused(tmp_path, env_id, over):
    limit = get_env_spec(env_id).max_episode_steps
    path = save_dataset(_one_episode(env_id, limit + over), tmp_path / "d.parquet")
    readers = (lambda: load_dataset(path), lambda: read_episode_facts(path),
               lambda: DatasetStream(path).validate())
    for read in readers:
        if over == 0:
            read()  # exactly the limit: a truncated episode, which every collection ends with
        else:
            with pytest.raises(DatasetError, match=f"{limit + over} steps, more than {env_id}'s time limit of {limit}"):
                read()


@pytest.mark.parametrize("env_id", sorted(ENVS))
@pytest.mark.parametrize(("reward", "steps", "episodes"), [
    (1e308, 1, 2),           # finite returns whose mean overflows
    (1e308, 2, 1),           # rewards whose sum overflows (the return column says inf)
    (-1e200, 1, 3),          # squares overflow (the standard deviation)
    (REWARD_LIMIT * 1.01, 1, 1),
    (REWARD_LIMIT / 2, 3, 1),  # each reward within the bound, their sum beyond it
])
def test_rewards_and_returns_whose_sums_overflow_are_refused(tmp_path, env_id, reward, steps, episodes):
    with np.errstate(over="ignore"):  # the writer sums the rewards to the return column: inf, as the attacker wants
        path = save_dataset(_one_episode(env_id, steps, reward, episodes), tmp_path / "d.parquet")
    with pytest.raises(DatasetError, match="episode 0's (reward|return|rewards sum)"):
        load_dataset(path)
    with pytest.raises(DatasetError):
        DatasetStream(path).validate()
    if steps == 1:  # the return column is the reward itself, which the facts reader sees
        with pytest.raises(DatasetError, match="episode 0's return"):
            read_episode_facts(path)


def test_large_but_bounded_rewards_still_load(tmp_path):
    ds = load_dataset(save_dataset(_one_episode("Acrobot-v1", 4, -1e9, 3), tmp_path / "d.parquet"))
    assert np.isfinite(ds.returns().mean()) and np.isfinite(ds.returns().std())


def test_a_seedless_v3_file_may_hold_a_null_typed_seed_column(tmp_path, base_tables):
    table = base_tables["Acrobot-v1"]
    meta = json.loads(table.schema.metadata[b"xrl"])
    meta["schema_version"] = 3
    table = table.set_column(table.column_names.index("seed"), "seed", pa.nulls(table.num_rows))
    pq.write_table(table.replace_schema_metadata({b"xrl": json.dumps(meta).encode()}), tmp_path / "d.parquet")
    assert load_dataset(tmp_path / "d.parquet").unreplayable_ids == [10, 11, 12]


# -- the same classes through a Minari import ------------------------------------------------------
def _minari_with(tmp_path, env_id: str, edit) -> object:
    """A Minari (hdf5) export of a small dataset whose episode 1 arrays ``edit(group)`` rewrites."""
    pytest.importorskip("minari")
    import h5py

    from xrl_core.data.minari_io import export_minari

    out = export_minari(_dataset(env_id), tmp_path / "m")
    (path,) = (out / "data").glob("*.hdf5")
    with h5py.File(path, "a") as f:
        edit(f["episode_1"])
    return out


def _replace(group, name: str, values) -> None:
    del group[name]
    group.create_dataset(name, data=values)


MINARI_CASES = {
    # end flags that only a cast makes booleans
    **{f"{flag}-{label}": (flag, value) for flag in ("terminations", "truncations")
       for label, value in (("half", 0.5), ("two", 2), ("nan", float("nan")), ("minus-one", -1))},
    # discrete actions that are no action
    **{f"actions-{label}": ("actions", value) for label, value in
       (("0.7", 0.7), ("nan", float("nan")), ("-1", -1), ("3", 3), ("huge", 2.0**70))},
    # rewards that overflow any sum
    **{f"rewards-{label}": ("rewards", value) for label, value in
       (("1e308", 1e308), ("inf", float("inf")), ("nan", float("nan")), ("over-limit", REWARD_LIMIT * 2))},
}


@pytest.mark.parametrize("case", sorted(MINARI_CASES))
def test_a_minari_episode_of_coercible_values_is_refused(tmp_path, case):
    from xrl_core.data.minari_io import import_minari

    name, value = MINARI_CASES[case]

    def edit(group):
        arr = np.array(group[name][()], dtype=np.float64)
        arr[-1 if name != "actions" else 0] = value
        _replace(group, name, arr)

    out = _minari_with(tmp_path, "Acrobot-v1", edit)
    with pytest.raises(DatasetError) as exc:
        import_minari(out)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("over", [1, 100])
def test_a_minari_episode_over_the_time_limit_is_refused(tmp_path, over):
    from xrl_core.data.minari_io import import_minari

    T = get_env_spec("Acrobot-v1").max_episode_steps + over

    def edit(group):
        _replace(group, "observations", np.zeros((T + 1, 6), np.float32))
        _replace(group, "actions", np.zeros(T, np.int64))
        _replace(group, "rewards", np.full(T, -1.0))
        _replace(group, "terminations", np.zeros(T, bool))
        flags = np.zeros(T, bool)
        flags[-1] = True
        _replace(group, "truncations", flags)

    with pytest.raises(DatasetError, match=f"{T} steps, more than Acrobot-v1's time limit of 500"):
        import_minari(_minari_with(tmp_path, "Acrobot-v1", edit))
