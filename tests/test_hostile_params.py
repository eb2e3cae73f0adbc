"""Issue 30: an inverted ``v_norm:v_min=5,v_max=1`` silently gave R = 1.

A generator over every declared parameter of every radical term and Q-estimator x {NaN, inf, -inf, their
spellings, out of range, wrong type} and every declared low/high pair x {inverted, equal, overflowing}:
each one InvalidParameterError of one line naming the parameter, never a value computed with.
"""

from __future__ import annotations

import numpy as np
import pytest

from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.metrics.q_estimators import Q_ESTIMATORS
from xrl_core.metrics.radical import RADICALS, v_norm
from xrl_core.foundations.params import resolve_params


def _owners():
    for name in RADICALS.names():
        yield f"metric {name!r}", RADICALS[name].params
    for name in Q_ESTIMATORS.names():
        yield f"Q-estimator {name!r}", Q_ESTIMATORS[name].PARAMS


NON_FINITE = [float("nan"), float("inf"), float("-inf"), "nan", "NaN", "inf", "-inf", "Infinity", "1e999", "-1e999"]


def _bad_values(spec):
    if spec.kind == "choice":
        return [*NON_FINITE, "", "x" * 10_000, "[[[]]]", 3, None]
    out = [*NON_FINITE, "abc", "[[1]]", "x" * 10_000, [1, 2], {"a": 1}]
    if spec.kind == "int":
        out += [1.5, "2.5"]
    if spec.min is not None:
        out += [spec.min - 1, spec.min - abs(spec.min) * 0.5 - 1e-9 if spec.min else -1e-9]
    if spec.max is not None:
        out += [spec.max + 1, spec.max * 10 + 1]
    if spec.kind != "optional_float":
        out.append(None)
    return out


CASES = [(owner, spec, value) for owner, specs in _owners() for spec in specs for value in _bad_values(spec)]


@pytest.mark.parametrize(("owner", "spec", "value"), CASES,
                         ids=[f"{o}-{s.name}-{str(v)[:12]}" for o, s, v in CASES])
def test_a_bad_value_is_one_line(owner, spec, value):
    specs = dict(_owners())[owner]
    with pytest.raises(InvalidParameterError) as e:
        resolve_params(specs, {spec.name: value}, owner)
    msg = str(e.value)
    assert "\n" not in msg and spec.name in msg and len(msg) < 400, msg


def _pairs():
    for owner, specs in _owners():
        for s in specs:
            if s.below is not None:
                yield owner, specs, s.name, s.below


PAIRS = list(_pairs())
PAIR_VALUES = {"inverted": (5.0, 1.0), "equal": (2.0, 2.0), "inverted_negative": (-1.0, -5.0),
               "overflowing": (-1e308, 1e308)}


def test_the_pairs_are_declared():
    """Every low/high pair of the radical terms and Q-estimators says which end is which."""
    names = {(o, low, high) for o, _, low, high in PAIRS}
    assert ("metric 'v_norm'", "v_min", "v_max") in names
    assert ("Q-estimator 'tabular'", "percentile_low", "percentile_high") in names
    for owner, specs in _owners():  # every name ending min/low has its max/high partner declared
        for s in specs:
            for lo, hi in (("min", "max"), ("low", "high")):
                if s.name.endswith(lo) and any(t.name == s.name[: -len(lo)] + hi for t in specs):
                    assert s.below == s.name[: -len(lo)] + hi, (owner, s.name)


@pytest.mark.parametrize("how", PAIR_VALUES)
@pytest.mark.parametrize(("owner", "specs", "low", "high"), PAIRS, ids=[f"{o}-{lo}" for o, _, lo, _ in PAIRS])
def test_an_inverted_or_empty_pair_is_refused(owner, specs, low, high, how):
    a, b = PAIR_VALUES[how]
    lo_spec = next(s for s in specs if s.name == low)
    hi_spec = next(s for s in specs if s.name == high)
    if lo_spec.min is not None or hi_spec.max is not None:  # bounded ends: invert within their limits
        lows = [x for x in (lo_spec.min, lo_spec.max) if x is not None]
        highs = [x for x in (hi_spec.min, hi_spec.max) if x is not None]
        if not lows or not highs or max(lows) < min(highs):
            pytest.skip("these ends cannot cross within their declared limits")
    with pytest.raises(InvalidParameterError) as e:
        resolve_params(specs, {low: a, high: b}, owner)
    msg = str(e.value)
    assert "\n" not in msg and low in msg and high in msg, msg


@pytest.mark.parametrize(("given", "data"), [({"v_min": 5.0}, (0.0, 3.0)), ({"v_max": -1.0}, (0.0, 3.0)),
                                             ({"v_min": 3.0}, (0.0, 3.0)), ({"v_max": 1e308}, (-1e308, 0.0))])
def test_v_norm_refuses_one_given_end_against_the_data(given, data):
    """One end given, the other from the data: an inverted, empty or overflowing range is refused too."""
    with pytest.raises(InvalidParameterError, match="v_norm's V range"):
        v_norm(np.array([0.5, 1.0, 2.0]), data, **given)


def test_v_norm_still_ranks_a_proper_range():
    np.testing.assert_allclose(v_norm(np.array([1.0, 3.0, 5.0]), (0.0, 10.0), v_min=1.0, v_max=5.0), [0.0, 0.5])
    assert np.all(v_norm(np.array([2.0, 2.0, 2.0]), (2.0, 2.0)) == 1.0)  # constant V of the data: constant term


def test_the_cli_refuses_an_inverted_v_norm(capsys, tiny_run):
    from xrl_core.cli.main import main

    run = tiny_run("LunarLander-v3")
    code = main(["rank", "--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset", str(run.frozen_dataset),
                 "--metric", "v_norm:v_min=5,v_max=1"])
    err = capsys.readouterr().err
    assert code != 0 and err.strip().splitlines()[-1].startswith("error: ") and "v_min" in err, err
