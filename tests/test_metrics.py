"""Radical terms: known answers on hand-computed arrays, and one test over the whole registry."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from xrl_core.foundations.errors import InvalidParameterError, UnknownNameError
from xrl_core.metrics import (
    RADICALS,
    MetricSpec,
    reference_distribution,
    report_metrics,
)
from xrl_core.metrics import radical as R

# Three steps, three actions; every number below is worked out by hand in the comments.
Q = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [4.0, 1.0, 1.0]])
A = np.array([2, 0, 1])
REW = np.array([1.0, -1.0, 0.5])
V = np.array([10.0, 20.0, 30.0, 40.0])
P = np.array([[1.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0]])


def test_delta_q():
    np.testing.assert_allclose(R.delta_q(Q), [2.0, 0.0, 3.0])


def test_classic_is_one():
    np.testing.assert_array_equal(R.classic(Q), [1.0, 1.0, 1.0])


def test_naive():
    # row 0: mean 2, std sqrt(2/3), taken 3 -> 1/sqrt(2/3); row 1: std 0 -> 0;
    # row 2: mean 2, std sqrt(2), taken 1 -> -1/sqrt(2)
    np.testing.assert_allclose(R.naive(Q, A), [1 / math.sqrt(2 / 3), 0.0, -1 / math.sqrt(2)])


def test_naive_float_noise_counts_as_zero_spread():
    x = 0.1 + 0.2  # rows that are equal up to the last bit must not give a large ratio
    q = np.array([[x, 0.3, 0.3]])
    assert R.naive(q, [0])[0] == 0.0


def test_bellman_terminated_and_truncated():
    # taken Q = [3, 0, 1]; gamma 0.9
    # t0: |3 - (1 + 0.9 * 0)| = 2;  t1: |0 - (-1 + 0.9 * 1)| = 0.1
    # t2 terminated: |1 - 0.5| = 0.5;  truncated: |1 - (0.5 + 0.9 * V(o_T) = 36)| = 35.5
    np.testing.assert_allclose(R.bellman(Q, A, REW, V, terminated=True, gamma=0.9), [2.0, 0.1, 0.5])
    np.testing.assert_allclose(R.bellman(Q, A, REW, V, terminated=False, gamma=0.9), [2.0, 0.1, 35.5])


def test_bellman_single_step():
    np.testing.assert_allclose(R.bellman([[2.0, 5.0]], [1], [1.0], [0.0, 3.0], terminated=True, gamma=0.5), [4.0])
    np.testing.assert_allclose(R.bellman([[2.0, 5.0]], [1], [1.0], [0.0, 3.0], terminated=False, gamma=0.5), [2.5])


def test_entropy():
    # deterministic -> 1, uniform -> 0, two of three equally -> 1 - log 2 / log 3
    np.testing.assert_allclose(R.entropy(P), [1.0, 0.0, 1 - math.log(2) / math.log(3)], atol=1e-12)


def test_entropy_renormalizes_and_handles_zero_rows():
    np.testing.assert_allclose(R.entropy([[2.0, 0.0], [0.0, 0.0]]), [1.0, 0.0], atol=1e-12)


def test_v_norm_dataset_range_given_range_and_zero_width():
    np.testing.assert_allclose(R.v_norm(V, (0.0, 50.0)), [0.2, 0.4, 0.6])
    np.testing.assert_allclose(R.v_norm(V, (0.0, 50.0), v_min=10.0, v_max=30.0), [0.0, 0.5, 1.0])
    np.testing.assert_allclose(R.v_norm(V, (5.0, 5.0)), [1.0, 1.0, 1.0])


def test_v_goal_and_its_guard():
    np.testing.assert_allclose(R.v_goal([-10.0, -5.0, -2.0, -1.0]), [10.0, 5.0, 2.0])
    np.testing.assert_allclose(R.v_goal([1.0, -2.0, -0.5]), [2.0, 4.0])
    # V(s_final) = 0: the denominator is eps
    np.testing.assert_allclose(R.v_goal([1.0, 2.0, 0.0], eps=1e-3), [1000.0, 2000.0])
    np.testing.assert_allclose(R.v_goal([1.0, 2.0, 1e-9], eps=0.5), [2.0, 4.0])


def test_v_goal_denominators():
    v = [4.0, -8.0, 2.0, 0.01]  # o_0..o_3; o_3 terminal
    np.testing.assert_allclose(R.v_goal(v), [400.0, 800.0, 200.0])  # default: o_T
    np.testing.assert_allclose(R.v_goal(v, final="last"), [400.0, 800.0, 200.0])
    # last_nonterminal: o_{T-1} = 2 for a terminated episode; o_T itself after a truncation
    np.testing.assert_allclose(R.v_goal(v, terminated=True, final="last_nonterminal"), [2.0, 4.0, 1.0])
    np.testing.assert_allclose(R.v_goal(v, terminated=False, final="last_nonterminal"), [400.0, 800.0, 200.0])
    # a terminated episode of one step has o_{T-1} = o_0
    np.testing.assert_allclose(R.v_goal([3.0, 0.0], terminated=True, final="last_nonterminal"), [1.0])
    # median_success: the dataset's constant, whatever this trajectory's own end
    np.testing.assert_allclose(R.v_goal(v, v_final_success_median=-4.0, final="median_success"), [1.0, 2.0, 0.5])
    np.testing.assert_allclose(R.v_goal(v, v_final_success_median=0.0, final="median_success", eps=0.5), [8.0, 16.0, 4.0])
    with pytest.raises(ValueError, match="median"):
        R.v_goal(v, final="median_success")
    assert R.v_goal_denominator(v, True, "last_nonterminal") == 2.0


def test_v_goal_final_parameter_and_labels():
    assert MetricSpec.parse("v_goal:final=median_success").label == "v_goal:final=median_success"
    assert MetricSpec.parse("v_goal:final=last").label == "v_goal"
    with pytest.raises(InvalidParameterError, match="last, last_nonterminal, median_success"):
        MetricSpec.parse("v_goal:final=first")
    labels = [m.label for m in report_metrics()]
    assert "v_goal:final=last_nonterminal" in labels and "v_goal:final=median_success" in labels


def test_kl_uniform():
    # KL(delta || uniform) = log 3; uniform -> 0; (1/2, 1/2, 0) -> log(3/2)
    np.testing.assert_allclose(R.kl(P, "uniform"), [math.log(3), 0.0, math.log(1.5)], atol=1e-12)


def test_kl_against_a_given_reference():
    x = reference_distribution("dirichlet", 3)  # (1, 2, 3) / 6
    p = np.array([[0.5, 0.25, 0.25]])
    expected = 0.5 * math.log(0.5 / (1 / 6)) + 0.25 * math.log(0.25 / (2 / 6)) + 0.25 * math.log(0.25 / (3 / 6))
    np.testing.assert_allclose(R.kl(p, "dirichlet"), [expected])
    np.testing.assert_allclose(x, [1 / 6, 2 / 6, 3 / 6])


def test_reference_distributions_known_values():
    from scipy.stats import norm

    # gaussian: N(1, 1) masses on [-0.5, 0.5], [0.5, 1.5], [1.5, 2.5], renormalized
    m = norm.cdf([0.5, 1.5, 2.5], loc=1) - norm.cdf([-0.5, 0.5, 1.5], loc=1)
    np.testing.assert_allclose(reference_distribution("gaussian", 3), m / m.sum(), rtol=1e-12)
    e = np.exp(-np.arange(3.0))
    np.testing.assert_allclose(reference_distribution("exponential", 3), e / e.sum())
    # beta(1/2, 1/2): the arcsine law, CDF (2/pi) asin(sqrt(x)), on thirds of [0, 1]
    c = 2 / math.pi * np.arcsin(np.sqrt([0.0, 1 / 3, 2 / 3, 1.0]))
    np.testing.assert_allclose(reference_distribution("beta", 3), np.diff(c), rtol=1e-10)
    np.testing.assert_allclose(reference_distribution("uniform", 4), [0.25] * 4)
    # the gaussian's centre is the middle index; for the 3x3 grid that is the action (0, 0)
    assert reference_distribution("gaussian", 9).argmax() == 4
    for name in R.KL_REFERENCES:
        x = reference_distribution(name, 9)
        assert np.all(x > 0) and math.isclose(x.sum(), 1.0)


def test_unknown_reference_lists_valid_ones():
    with pytest.raises(UnknownNameError, match="gaussian"):
        reference_distribution("cauchy", 3)


# -- the whole registry -------------------------------------------------------------------------
def _inputs(T: int, K: int, seed: int, degenerate: bool = False):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(T, K)) * 10
    probs = rng.dirichlet(np.ones(K), size=T)
    v = rng.normal(size=T + 1) * 5
    if degenerate:
        q[:] = 3.0  # zero spread everywhere
        probs[:] = 0.0
        probs[:, 0] = 1.0  # deterministic policy with zeros in it
        v[-1] = 0.0  # V(s_final) = 0
    return SimpleNamespace(q_t=q, a_t=rng.integers(0, K, T), r_t=rng.normal(size=T), v_t=v, probs_t=probs,
                           terminated=bool(seed % 2), gamma=0.99, v_range=(float(v.min()), float(v.max())),
                           v_final_success_median=0.0 if degenerate else float(np.abs(v).mean()))


@pytest.mark.parametrize("name", RADICALS.names())
@pytest.mark.parametrize("T,K,degenerate", [(1, 3, False), (7, 4, False), (5, 9, False), (6, 3, True), (1, 9, True), (0, 3, False)])
def test_every_term_shape_finite_deterministic(name, T, K, degenerate):
    term = RADICALS[name]
    inp = _inputs(T, K, seed=T * 10 + K, degenerate=degenerate)
    out = term(inp)
    assert out.shape == (T,)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, term(inp))


@pytest.mark.parametrize("name", RADICALS.names())
def test_every_term_declares_its_parameters_for_a_ui(name):
    term = RADICALS[name]
    d = term.to_dict()
    assert d["name"] == name and d["formula"] and d["title"]
    for p in d["params"]:
        assert set(p) == {"name", "kind", "default", "min", "max", "choices", "help"}
        assert p["help"]
        # the default passes its own validation
        spec = next(s for s in term.params if s.name == p["name"])
        assert spec.validate(spec.default) == spec.default or spec.default is None


def test_every_kl_reference_through_the_registry():
    inp = _inputs(4, 3, seed=1)
    for spec in report_metrics():
        if spec.name == "kl":
            out = spec.term(inp, spec.param_dict)
            assert out.shape == (4,) and np.all(out >= 0) and np.all(np.isfinite(out))


def test_shape_checks():
    with pytest.raises(ValueError, match="shape"):
        R.naive(np.zeros(3), [0, 0, 0])
    with pytest.raises(ValueError, match="a_t"):
        R.naive(Q, [0, 1])
    with pytest.raises(ValueError, match="outside"):
        R.naive(Q, [0, 1, 3])
    with pytest.raises(ValueError, match="v_t"):
        R.bellman(Q, A, REW, V[:-1], terminated=True, gamma=0.9)
    with pytest.raises(ValueError, match="negative"):
        R.entropy([[0.5, -0.5]])


# -- parameters and names -----------------------------------------------------------------------
def test_unknown_metric_lists_valid_names():
    with pytest.raises(UnknownNameError) as err:
        MetricSpec.parse("vgoal")
    msg = str(err.value)
    assert "v_goal" in msg and "classic" in msg and "Did you mean 'v_goal'" in msg


def test_metric_spec_parsing_and_labels():
    assert MetricSpec.parse("v_goal").label == "v_goal"
    s = MetricSpec.parse("kl:gaussian")
    assert s.param_dict["reference"] == "gaussian" and s.label == "kl:gaussian"
    s = MetricSpec.parse("kl:reference=beta,beta_a=2")
    assert s.param_dict["beta_a"] == 2.0 and s.label == "kl:beta,beta_a=2"
    assert MetricSpec.parse("v_goal", {"eps": "0.5"}).label == "v_goal:eps=0.5"
    assert MetricSpec.parse("kl").label == "kl"  # uniform is the default reference


@pytest.mark.parametrize("text,params,match", [
    ("v_goal", {"eps": 0}, "at least"),
    ("v_goal", {"eps": "abc"}, "number"),
    ("v_goal", {"epsilon": 1}, "no parameter 'epsilon'"),
    ("kl:cauchy", None, "must be one of"),
    ("naive:3", None, "no primary parameter"),
    ("v_norm", {"v_min": "nan"}, "finite"),
])
def test_bad_parameters(text, params, match):
    with pytest.raises(InvalidParameterError, match=match):
        MetricSpec.parse(text, params)


def test_report_metrics_cover_registry_and_every_reference():
    labels = [s.label for s in report_metrics()]
    for name in RADICALS.names():
        assert any(label.split(":")[0] == name for label in labels)
    assert [lb for lb in labels if lb.startswith("kl")] == ["kl", "kl:gaussian", "kl:exponential", "kl:dirichlet", "kl:beta"]
