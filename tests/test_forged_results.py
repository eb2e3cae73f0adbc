"""Issue 30, "forged results served": every stored and shipped result is a verified entry.

A generator: every store (the fidelity cache, the shipped fidelity results, the ranking cache, the
shipped rankings, the counterfactual cache, the dataset content keys) x every forgery class (a value
edited under the old header, a truncated file, an entry of another key, of another namespace, and an
edited payload whose sha256 was recomputed under the old key, over every schema-breaking edit of the
store). A forged entry is never served: a cache copy is removed (or made again), a shipped copy is
ignored, kept, and reported.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from xrl_core.data import shipped
from xrl_core.foundations.cache import ENTRY_FORMAT

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_FIDELITY = sorted((ROOT / "assets" / "fidelity").glob("*.json"))[0]
SHIPPED_RANKING = sorted((ROOT / "assets" / "rankings").glob("*.json"))[0]
SHIPPED_INPUTS = sorted((ROOT / "assets" / "episode_inputs").glob("*.json"))[0]


def _split(path: Path) -> tuple[dict, bytes]:
    head, _, payload = path.read_bytes().partition(b"\n")
    return json.loads(head), payload


def _write(path: Path, head: dict, payload: bytes) -> None:
    path.write_bytes(json.dumps(head).encode() + b"\n" + payload)


def _header(namespace: str, key: str, payload: bytes) -> dict:
    return {"xrl_cache": ENTRY_FORMAT, "namespace": namespace, "key": key,
            "sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}


def _edited(payload: bytes, edit: Callable[[dict], None]) -> bytes:
    d = json.loads(payload)
    edit(d)
    return json.dumps(d).encode()


# -- the stores -------------------------------------------------------------------------------------------
def _first_metric(d):
    return d["metrics"][next(iter(d["metrics"]))]


def _share(d):
    return _first_metric(d)["window"]["vs_random"]["share"]


def _set(get, **values):
    return lambda d: get(d).update(values)


FIDELITY_PLAUSIBLE = _set(_share, mean=0.95, low=0.9, high=0.99)  # would read "faithful"
FIDELITY_BAD = {
    "share_above_one": _set(_share, mean=1.7, high=1.8),
    "share_nan": _set(_share, mean=math.nan),
    "share_inf": _set(_share, high=math.inf),
    "interval_inverted": _set(_share, low=0.9, high=0.1),
    "count_negative": _set(_share, n=-3),
    "count_string": _set(_share, n="50"),
    "payload_of_another_key": lambda d: d.update(key="0" * 32),
    "another_agent": lambda d: d.update(agent_sha256="f" * 64),
    "another_dataset": lambda d: d["dataset"].update(content_key="0" * 16),
    "window_without_least": lambda d: _first_metric(d)["window"].pop("vs_least"),
    "metrics_a_list": lambda d: d.update(metrics=[1, 2]),
    "metric_a_string": lambda d: d["metrics"].update({next(iter(d["metrics"])): "faithful"}),
    "zero_change_above_one": lambda d: _first_metric(d)["window"]["statemask"]["zero_change"].update(metric=3.0),
    "worse_rate_negative": lambda d: _first_metric(d)["worse_rate"]["top_steps"].update(mean=-0.5, low=-0.6),
}


def _row(d):
    return d["rows"][0]


RANKING_PLAUSIBLE = _set(_row, importance=1e9)
RANKING_BAD = {
    "importance_nan": _set(_row, importance=math.nan),
    "importance_string": _set(_row, importance="high"),
    "return_inf": _set(_row, **{"return": -math.inf}),
    "rank_repeated": lambda d: d["rows"][1].update(rank=d["rows"][0]["rank"]),
    "episode_repeated": lambda d: d["rows"][1].update(episode_id=d["rows"][0]["episode_id"]),
    "episode_float": _set(_row, episode_id=1.5),
    "success_string": _set(_row, success="yes"),
    "row_without_return": lambda d: _row(d).pop("return"),
    "rows_an_object": lambda d: d.update(rows={}),
}


def _inputs(d):
    return d["episodes"][next(iter(d["episodes"]))]


def _scaled(name: str, factor: float):
    def edit(d):
        from xrl_core.explain.episode_store import _decode, _encode

        _inputs(d)[name] = _encode(_decode(_inputs(d)[name]) * factor)
    return edit


INPUTS_PLAUSIBLE = _scaled("q_t", 1.5)  # other Q, still well formed: only the checksum tells
INPUTS_BAD = {
    "gamma_nan": lambda d: d.update(gamma=math.nan),
    "gamma_string": lambda d: d.update(gamma="0.99"),
    "v_range_short": lambda d: d.update(v_range=[0.0]),
    "pi_not_a_distribution": _scaled("probs_t", 2.0),
    "v_one_row_short": lambda d: _inputs(d)["v_t"].update(shape=[_inputs(d)["v_t"]["shape"][0] - 1]),
    "bytes_not_base64": lambda d: _inputs(d)["q_t"].update(f8="not base64!"),
    "q_nan": _scaled("q_t", math.nan),
    "episode_id_not_a_number": lambda d: d["episodes"].update({"one": _inputs(d)}),
    "episodes_a_list": lambda d: d.update(episodes=[1, 2]),
}


@dataclass
class Store:
    name: str
    namespace: str
    shipped: bool
    plausible: Callable[[dict], None]  # an edit the schema alone cannot tell (the checksum does)
    bad: dict  # schema-breaking edits


STORES = [
    Store("fidelity-cache", "fidelity", False, FIDELITY_PLAUSIBLE, FIDELITY_BAD),
    Store("fidelity-shipped", "fidelity", True, FIDELITY_PLAUSIBLE, FIDELITY_BAD),
    Store("rankings-cache", "rankings", False, RANKING_PLAUSIBLE, RANKING_BAD),
    Store("rankings-shipped", "rankings", True, RANKING_PLAUSIBLE, RANKING_BAD),
    Store("episode-inputs-cache", "episode_inputs", False, INPUTS_PLAUSIBLE, INPUTS_BAD),
    Store("episode-inputs-shipped", "episode_inputs", True, INPUTS_PLAUSIBLE, INPUTS_BAD),
]
SHIPPED = {"fidelity": SHIPPED_FIDELITY, "rankings": SHIPPED_RANKING, "episode_inputs": SHIPPED_INPUTS}


@pytest.fixture
def places(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("XRL_NO_CACHE", raising=False)
    monkeypatch.setenv("XRL_ASSETS", str(tmp_path / "assets"))
    shipped.take_problems()
    return tmp_path


def _install(store: Store, root: Path) -> tuple[Path, str]:
    """The real shipped entry of ``store``'s namespace, placed where ``store`` reads it."""
    source = SHIPPED[store.namespace]
    folder = root / ("assets" if store.shipped else "cache") / store.namespace
    folder.mkdir(parents=True)
    shutil.copy(source, folder / source.name)
    return folder / source.name, source.stem


def _read(store: Store, key: str):
    if store.namespace == "fidelity":
        from xrl_core.explain.fidelity import stored_result

        d = json.loads(_split(SHIPPED_FIDELITY)[1])  # as every caller asks: by key, agent and dataset
        return stored_result(key, d["agent_sha256"], d["dataset"]["content_key"])
    if store.namespace == "episode_inputs":
        from xrl_core.explain.episode_store import stored_episode_inputs

        return stored_episode_inputs(key)
    from xrl_core.explain.ranking_store import stored_ranking

    return stored_ranking(key)


def _forgeries(store: Store) -> dict[str, Callable[[Path, str], None]]:
    ns = store.namespace

    def edit_value(path, key):
        head, payload = _split(path)
        _write(path, head, _edited(payload, store.plausible))

    def truncate(path, key):
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])

    def swap_key(path, key):  # a consistent entry of another key under this key's name
        _, payload = _split(path)
        _write(path, _header(ns, "1" * 32, payload), payload)

    def other_namespace(path, key):
        _, payload = _split(path)
        _write(path, _header("rankings" if ns == "fidelity" else "fidelity", key, payload), payload)

    def no_header(path, key):  # the format before entries were verified
        _, payload = _split(path)
        path.write_bytes(payload)

    out = {"edit_value": edit_value, "truncate": truncate, "swap_key": swap_key, "other_namespace": other_namespace,
           "no_header": no_header}
    for name, edit in store.bad.items():
        def recomputed(path, key, edit=edit):
            _, payload = _split(path)
            forged = _edited(payload, edit)
            _write(path, _header(ns, key, forged), forged)

        out[f"recomputed_sha256:{name}"] = recomputed
    return out


CASES = [(s, f) for s in STORES for f in _forgeries(s)]


@pytest.mark.parametrize(("store", "forgery"), CASES, ids=[f"{s.name}-{f}" for s, f in CASES])
def test_a_forged_entry_is_never_served(places, store, forgery):
    path, key = _install(store, places)
    genuine = _read(store, key)
    assert genuine is not None, "the genuine entry must be served (else the test proves nothing)"
    shipped.take_problems()
    _forgeries(store)[forgery](path, key)
    forged = path.read_bytes()
    assert _read(store, key) is None
    if store.shipped:  # ignored and reported, never removed
        assert path.read_bytes() == forged
        problems = shipped.take_problems()
        assert len(problems) == 1 and path.name in problems[0] and "\n" not in problems[0], problems
        assert "ignored" in problems[0]
    else:  # removed
        assert not path.exists()


@pytest.mark.parametrize("store", STORES, ids=[s.name for s in STORES])
def test_the_plausible_edit_passes_the_schema(places, store):
    """The edit of ``edit_value`` changes what is read (a forged verdict or ranking) and only the checksum
    can tell it: with the checksum recomputed it is served; the checksum is what refuses it above."""
    path, key = _install(store, places)
    _, payload = _split(path)
    forged = _edited(payload, store.plausible)
    _write(path, _header(store.namespace, key, forged), forged)
    assert _read(store, key) is not None


def test_shipped_files_are_verified_entries_with_the_old_payload_bytes():
    """Every shipped fidelity result and ranking is a verified entry of its namespace, and passes its schema."""
    from xrl_core.explain.fidelity import check_payload
    from xrl_core.explain.episode_store import valid_episode_inputs
    from xrl_core.explain.ranking_store import valid_ranking

    for folder, validate in (("fidelity", None), ("rankings", valid_ranking), ("episode_inputs", valid_episode_inputs)):
        files = sorted((ROOT / "assets" / folder).glob("*.json"))
        assert files
        for f in files:
            value = shipped.check_entry(f.read_bytes(), folder, f.stem, validate)
            if folder == "fidelity":
                check_payload(value, f.stem)


def test_a_stored_fidelity_result_round_trips_through_the_verified_format(places):
    """store_result writes what stored_result serves (a verified entry), and refuses to store a payload that
    would not be served."""
    from xrl_core.explain import fidelity

    _, payload = _split(SHIPPED_FIDELITY)
    d = json.loads(payload)

    class Result:
        def to_dict(self):
            return copy.deepcopy({k: v for k, v in d.items() if k != "key"})

    key = SHIPPED_FIDELITY.stem
    path = fidelity.store_result(Result(), key)
    head, _ = _split(path)
    assert head["namespace"] == "fidelity" and head["key"] == key
    assert fidelity.stored_result(key)["metrics"].keys() == d["metrics"].keys()

    class Broken(Result):
        def to_dict(self):
            out = super().to_dict()
            FIDELITY_BAD["share_nan"](out)
            return out

    with pytest.raises(ValueError):
        fidelity.store_result(Broken(), key)


# -- the caches that a UI fills ---------------------------------------------------------------------------
def _forge_json_entry(path: Path, namespace: str, key: str, how: str, edit: Callable[[dict], None]) -> None:
    head, payload = _split(path)
    if how == "edit_value":
        _write(path, head, _edited(payload, edit))
    elif how == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "swap_key":
        _write(path, _header(namespace, "1" * 32, payload), payload)
    elif how == "other_namespace":
        _write(path, _header("fidelity", key, payload), payload)
    elif how == "recomputed_sha256":
        forged = _edited(payload, edit)
        _write(path, _header(namespace, key, forged), forged)


JSON_FORGERIES = ("edit_value", "truncate", "swap_key", "other_namespace", "recomputed_sha256")
CONTENT_KEY_BAD = {"not_hex": lambda d: d.update(content_key="zzzzzzzzzzzzzzzz"),
                   "too_long": lambda d: d.update(content_key="0" * 32), "a_number": lambda d: d.update(content_key=7)}


@pytest.mark.parametrize("how", JSON_FORGERIES)
@pytest.mark.parametrize("bad", CONTENT_KEY_BAD, ids=list(CONTENT_KEY_BAD))
def test_dataset_content_keys(places, how, bad):
    from xrl_core.explain.ranking_store import dataset_content_key

    calls = []

    class Loaded:
        def content_key(self):
            calls.append(1)
            return "0123456789abcdef"

    assert dataset_content_key("d.parquet", "CartPole-v1", "ab" * 32, Loaded) == "0123456789abcdef"
    (path,) = (places / "cache" / "dataset_content_keys").glob("*.json")
    _forge_json_entry(path, "dataset_content_keys", path.stem, how, CONTENT_KEY_BAD[bad])
    assert dataset_content_key("d.parquet", "CartPole-v1", "ab" * 32, Loaded) == "0123456789abcdef"
    assert len(calls) == 2  # made again, the forged value not served


@pytest.fixture(scope="module")
def lander():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled("LunarLander-v3")
    ds = load_dataset(b.dataset("frozen"), "LunarLander-v3")
    return load_agent(b.agent, "LunarLander-v3"), min(ds.trajectories, key=lambda t: t.length)


def _branch(d):
    return d["branches"][0]


def _prefix_reward(d):
    _branch(d)["rewards"][0] += 5.0


COUNTERFACTUAL_BAD = {
    "reward_nan": lambda d: _branch(d)["rewards"].__setitem__(-1, math.nan),
    "shared_prefix_edited": _prefix_reward,
    "action_index_out_of_range": _set(_branch, action_index=99),
    "step_beyond_the_episode": lambda d: [b.update(step=10 ** 6) for b in d["branches"] + d["nulls"]],
}


@pytest.mark.parametrize("how", JSON_FORGERIES)
@pytest.mark.parametrize("bad", COUNTERFACTUAL_BAD, ids=list(COUNTERFACTUAL_BAD))
def test_counterfactual_cache(places, lander, how, bad):
    from xrl_core.counterfactuals.records import CounterfactualConfig, cached_counterfactuals

    agent, traj = lander
    config = CounterfactualConfig(branch_steps=(3,), alternatives=(1,))
    first = cached_counterfactuals(agent, traj, config, workers=1).to_dict(with_actions=True)["branches"]
    (path,) = (places / "cache" / "counterfactuals").glob("*.json")
    _forge_json_entry(path, "counterfactuals", path.stem, how, COUNTERFACTUAL_BAD[bad])
    again = cached_counterfactuals(agent, traj, config, workers=1).to_dict(with_actions=True)["branches"]
    assert json.dumps(again) == json.dumps(first)
