"""Radical terms R(s_t, a_t): pure functions over one trajectory's arrays, in a registry.

State importance is ``I(s_t, a_t) = dQ(s_t) * R(s_t, a_t)`` with ``dQ(s) = max_a Q(s,a) - min_a Q(s,a)``.
Every function here returns R for the steps t = 0..T-1 of one trajectory, shape (T,). Array names
carry their time index:

========== ========= ==========================================================================
name       shape     meaning
========== ========= ==========================================================================
q_t        (T, K)    Q(o_t, k) for the K actions (or action-grid points), from a Q-estimator
a_t        (T,)      index of the action taken at step t (continuous: nearest grid point)
r_t        (T,)      reward of step t
v_t        (T+1,)    V(o_t) for o_0..o_T; v_t[-1] is V(s_final)
probs_t    (T, K)    pi(k | o_t)
========== ========= ==========================================================================

Dataset-level inputs (the same for every trajectory a scorer scores): ``v_range`` (min and max V
over the dataset's observations, for ``v_norm``) and ``v_final_success_median`` (the median
|V(o_T)| over the dataset's successful episodes, for ``v_goal:final=median_success``).

Each term declares its parameters as :class:`ParamSpec` data. For finite inputs every term returns
finite values; the degenerate cases are written in each docstring and in docs/METRICS.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from xrl_core.foundations.errors import InvalidParameterError, UnknownNameError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.params import ParamSpec, resolve_params
from xrl_core.foundations.registry import Registry

# A standard deviation at or below this fraction of the Q scale is float noise, not spread.
STD_RELATIVE_TOLERANCE = 1e-9


# -- shape checks -----------------------------------------------------------------------------
def _as_2d(name: str, x, T: int | None = None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 1:
        raise ValueError(f"{name} must have shape (T, K) with K >= 1; got {x.shape}")
    if T is not None and x.shape[0] != T:
        raise ValueError(f"{name} has {x.shape[0]} rows, expected T = {T}")
    return x


def _as_1d(name: str, x, n: int | None = None, dtype=np.float64) -> np.ndarray:
    x = np.asarray(x, dtype=dtype)
    if x.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional; got shape {x.shape}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{name} has length {x.shape[0]}, expected {n}")
    return x


def _actions(a_t, T: int, K: int) -> np.ndarray:
    a = _as_1d("a_t", a_t, T, dtype=np.int64)
    if T and (a.min() < 0 or a.max() >= K):
        raise ValueError(f"a_t holds indices outside 0..{K - 1}")
    return a


def delta_q(q_t) -> np.ndarray:
    """dQ(s_t) = max_k Q(s_t, k) - min_k Q(s_t, k), shape (T,)."""
    q = _as_2d("q_t", q_t)
    return q.max(axis=1) - q.min(axis=1)


# -- the radical terms ------------------------------------------------------------------------
def classic(q_t) -> np.ndarray:
    """R(s_t, a_t) = 1, so I = dQ: the HIGHLIGHTS importance."""
    q = _as_2d("q_t", q_t)
    return np.ones(q.shape[0])


def naive(q_t, a_t) -> np.ndarray:
    """R(s_t, a_t) = (Q(s_t, a_t) - mean_k Q(s_t, k)) / std_k Q(s_t, k).

    The standard deviation is the population one (ddof = 0) over the K actions. Where it is zero
    (at or below 1e-9 * (1 + max_k |Q(s_t, k)|), which is float noise) R = 0.
    """
    q = _as_2d("q_t", q_t)
    T, K = q.shape
    a = _actions(a_t, T, K)
    mean = q.mean(axis=1)
    std = q.std(axis=1)
    taken = q[np.arange(T), a]
    spread = std > STD_RELATIVE_TOLERANCE * (1.0 + np.abs(q).max(axis=1, initial=0.0))
    out = np.zeros(T)
    out[spread] = (taken[spread] - mean[spread]) / std[spread]
    return out


def bellman(q_t, a_t, r_t, v_t, terminated: bool, gamma: float) -> np.ndarray:
    """R(s_t, a_t) = |Q(s_t, a_t) - (r_t + gamma * Q(s_{t+1}, a_{t+1}))|.

    a_{t+1} is the action taken at the next step. At the last step (t = T-1) there is no next
    action: after termination Q(s_T, .) = 0; otherwise (time limit, or a cut-off episode) the
    critic's V(o_T) = E_{a~pi} Q(s_T, a) stands in for it, as SB3 bootstraps at truncation.
    """
    q = _as_2d("q_t", q_t)
    T, K = q.shape
    a = _actions(a_t, T, K)
    r = _as_1d("r_t", r_t, T)
    v = _as_1d("v_t", v_t, T + 1)
    if T == 0:
        return np.zeros(0)
    taken = q[np.arange(T), a]
    q_next = np.empty(T)
    q_next[:-1] = taken[1:]
    q_next[-1] = 0.0 if terminated else v[-1]
    return np.abs(taken - (r + float(gamma) * q_next))


def entropy(probs_t) -> np.ndarray:
    """R(s_t) = 1 - H(pi(.|s_t)) / log K, with H = -sum_k p_k log p_k and 0 log 0 = 0.

    1 for a deterministic policy, 0 for a uniform one. Rows are renormalized to sum to 1 first;
    with a single action (K = 1) R = 1. Results are clipped to [0, 1] against float noise.
    """
    p = _probs(probs_t)
    T, K = p.shape
    if K == 1:
        return np.ones(T)
    with np.errstate(divide="ignore", invalid="ignore"):
        plogp = np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    h = -plogp.sum(axis=1)
    return np.clip(1.0 - h / math.log(K), 0.0, 1.0)


def v_norm(v_t, v_range, v_min: float | None = None, v_max: float | None = None) -> np.ndarray:
    """R(s_t) = (V(s_t) - V_min) / (V_max - V_min).

    V_min and V_max are the dataset's range of V over all its observations (``v_range``) unless
    given. Values outside a given range are not clipped. A range of zero width gives R = 1, so the
    metric then ranks like ``classic``.
    """
    v = _as_1d("v_t", v_t)
    if v.shape[0] < 1:
        raise ValueError("v_t needs at least V(o_0)")
    lo_data, hi_data = (float(x) for x in v_range)
    lo = lo_data if v_min is None else float(v_min)
    hi = hi_data if v_max is None else float(v_max)
    width = hi - lo
    if (v_min is not None or v_max is not None) and not (width > 0 and math.isfinite(width)):
        # A range the user gave (one end or both): inverted, empty or overflowing is refused, not R = 1.

        ends = (f"v_min={lo:.6g}{' (given)' if v_min is not None else ' (the data min V)'},"
                f" v_max={hi:.6g}{' (given)' if v_max is not None else ' (the data max V)'}")
        raise InvalidParameterError(f"v_norm's V range is {'empty' if width == 0 else 'inverted' if width < 0 else 'unusable'}"
                                    f" ({ends}); give v_min < v_max")
    if not width > 0:  # every V of the data equal: the term is constant
        return np.ones(v.shape[0] - 1)
    return (v[:-1] - lo) / width


V_GOAL_FINALS = ("last", "last_nonterminal", "median_success")


def v_goal_denominator(v_t, terminated: bool = False, final: str = "last",
                       v_final_success_median: float = float("nan")) -> float:
    """|V(s_final)| before the eps guard, for the reading of s_final that ``final`` names.

    - ``last`` (the paper's literal reading, the default): o_T, the trajectory's last observation.
    - ``last_nonterminal``: the last observation the critic was trained on. For a terminated
      episode that is o_{T-1} (PPO never bootstraps from a terminal o_T); a truncated or cut-off
      episode's o_T is not terminal, so it stays. An episode without steps has only o_0.
    - ``median_success``: a dataset-level constant, ``v_final_success_median`` (the median
      |V(o_T)| over the dataset's successful episodes; see Scorer). Any constant denominator ranks
      exactly like mean_t(dQ * |V(s_t)|).
    """
    v = _as_1d("v_t", v_t)
    if v.shape[0] < 1:
        raise ValueError("v_t needs at least V(o_0)")
    if final == "last":
        return abs(float(v[-1]))
    if final == "last_nonterminal":
        return abs(float(v[-2] if terminated and v.shape[0] >= 2 else v[-1]))
    if final == "median_success":
        c = float(v_final_success_median)
        if not math.isfinite(c):
            raise ValueError("v_goal:final=median_success needs the dataset's median |V(o_T)| (score through a Scorer)")
        return abs(c)
    raise ValueError(f"unknown v_goal final {final!r}; valid: {', '.join(V_GOAL_FINALS)}")


def v_goal(v_t, terminated: bool = False, v_final_success_median: float = float("nan"), eps: float = 1e-3,
           final: str = "last") -> np.ndarray:
    """R(s_t) = |V(s_t) / V(s_final)|; s_final as ``final`` says (default o_T, see :func:`v_goal_denominator`).

    The denominator is max(|V(s_final)|, eps), so a final value near zero gives a large but finite R.
    """
    v = _as_1d("v_t", v_t)
    denominator = v_goal_denominator(v, terminated, final, v_final_success_median)
    return np.abs(v[:-1]) / max(denominator, float(eps))


def kl(probs_t, reference: str = "uniform", eps: float = 1e-12, sigma: float = 1.0, rate: float = 1.0,
       alpha: float = 1.0, beta_a: float = 0.5, beta_b: float = 0.5) -> np.ndarray:
    """R(s_t) = KL(pi(.|s_t) || X) = sum_k p_k (log p_k - log x_k), with 0 log 0 = 0.

    X is a fixed distribution over the K action indices, built by :func:`reference_distribution`.
    p_k is floored at ``eps`` inside the log only; X is strictly positive by construction.
    Results are clipped at 0 against float noise.
    """
    p = _probs(probs_t)
    T, K = p.shape
    x = reference_distribution(reference, K, sigma=sigma, rate=rate, alpha=alpha, beta_a=beta_a, beta_b=beta_b)
    terms = np.where(p > 0, p * (np.log(np.maximum(p, eps)) - np.log(x)[None, :]), 0.0)
    return np.maximum(terms.sum(axis=1), 0.0)


def _probs(probs_t) -> np.ndarray:
    p = _as_2d("probs_t", probs_t)
    if p.size and p.min() < 0:
        raise ValueError("probs_t holds negative probabilities")
    total = p.sum(axis=1, keepdims=True)
    # A row of zeros carries no information; read it as uniform rather than divide by zero.
    return np.where(total > 0, p / np.where(total > 0, total, 1.0), 1.0 / p.shape[1])


# -- KL reference distributions ---------------------------------------------------------------
KL_REFERENCES = ("uniform", "gaussian", "exponential", "dirichlet", "beta")


def reference_distribution(name: str, K: int, sigma: float = 1.0, rate: float = 1.0, alpha: float = 1.0,
                           beta_a: float = 0.5, beta_b: float = 0.5) -> np.ndarray:
    """A strictly positive distribution over the action indices 0..K-1, shape (K,).

    - ``uniform``: 1/K each.
    - ``gaussian``: the mass of N(mu = (K-1)/2, sigma^2) on [k - 1/2, k + 1/2], renormalized: a
      discretized normal centred on the middle index.
    - ``exponential``: the mass of Exp(rate) on [k, k + 1], renormalized, i.e. p_k ~ exp(-rate * k):
      low indices likely, high ones rare.
    - ``dirichlet``: the mean of Dirichlet(alpha_0..alpha_{K-1}) with alpha_k = alpha + k, i.e.
      p_k = (alpha + k) / (K alpha + K (K-1) / 2): a mild preference for higher indices that tends
      to uniform as alpha grows.
    - ``beta``: the mass of Beta(beta_a, beta_b) on [k/K, (k+1)/K]: the index range mapped onto
      [0, 1] in K equal bins. The defaults (0.5, 0.5) put the mass on the first and last indices.

    For continuous envs the indices are those of the action grid (itertools.product order; for the
    3x3 LunarLanderContinuous grid the middle index 4 is the action (0, 0)).
    """
    # Rebuilt for every trajectory otherwise; the copy keeps the cached array safe from callers.
    return _reference(name, int(K), float(sigma), float(rate), float(alpha), float(beta_a), float(beta_b)).copy()


@functools.lru_cache(maxsize=256)
def _reference(name: str, K: int, sigma: float, rate: float, alpha: float, beta_a: float, beta_b: float) -> np.ndarray:
    if name not in KL_REFERENCES:
        raise UnknownNameError(f"unknown KL reference {name!r}. Valid names: {', '.join(KL_REFERENCES)}.")
    k = np.arange(K, dtype=np.float64)
    if name == "uniform":
        x = np.ones(K)
    elif name == "gaussian":
        mu = (K - 1) / 2.0
        cdf = np.vectorize(lambda z: 0.5 * (1.0 + math.erf(z / (sigma * math.sqrt(2.0)))))
        x = cdf(k + 0.5 - mu) - cdf(k - 0.5 - mu)
    elif name == "exponential":
        x = np.exp(-rate * k)
    elif name == "dirichlet":
        x = alpha + k
    else:
        edges = np.linspace(0.0, 1.0, K + 1)
        x = np.diff(lazy_import("scipy.special").betainc(beta_a, beta_b, edges))
    # Far tails of the gaussian underflow to 0; a floor keeps KL finite and X a distribution.
    x = np.maximum(x, 1e-300)
    return x / x.sum()


# -- registry ---------------------------------------------------------------------------------
INPUT_NAMES = ("q_t", "a_t", "r_t", "v_t", "probs_t", "terminated", "gamma", "v_range", "v_final_success_median")


@dataclass(frozen=True)
class RadicalTerm:
    """A registered radical term: the pure function, the inputs it reads and its parameters."""

    name: str
    fn: Callable[..., np.ndarray] = field(repr=False)
    inputs: tuple[str, ...]
    params: tuple[ParamSpec, ...] = ()
    title: str = ""
    formula: str = ""
    primary: str | None = None  # the parameter ``name:value`` sets, e.g. kl:gaussian
    # Parameter sets `xrl reproduce` scores besides the defaults (kl's references come from ``primary``).
    report_variants: tuple[dict, ...] = ()

    def resolve(self, params: dict | None) -> dict:
        return resolve_params(self.params, params, f"metric {self.name!r}")

    def __call__(self, inputs, params: dict | None = None, resolved: bool = False) -> np.ndarray:
        """R for every step of ``inputs`` (anything with the attributes of :data:`INPUT_NAMES`).

        ``resolved=True`` says ``params`` are already complete and checked (skips validation).
        """
        values = dict(params) if resolved else self.resolve(params)
        args = {name: getattr(inputs, name) for name in self.inputs}
        return self.fn(**args, **values)

    def to_dict(self) -> dict:
        return {"name": self.name, "title": self.title, "formula": self.formula, "inputs": list(self.inputs),
                "params": [p.to_dict() for p in self.params], "primary": self.primary,
                "report_variants": [dict(v) for v in self.report_variants]}


RADICALS: Registry[RadicalTerm] = Registry("metric")


def register_radical(term: RadicalTerm) -> RadicalTerm:
    unknown = [n for n in term.inputs if n not in INPUT_NAMES]
    if unknown:
        raise ValueError(f"radical {term.name}: unknown inputs {unknown}; available: {INPUT_NAMES}")
    return RADICALS.register(term.name, term)


def get_radical(name: str) -> RadicalTerm:
    return RADICALS[name]


register_radical(RadicalTerm("classic", classic, ("q_t",), title="Classic (dQ only)", formula="1"))
register_radical(RadicalTerm("naive", naive, ("q_t", "a_t"), title="Naive normalization",
                             formula="(Q(s,a) - mean_a Q(s,.)) / std_a Q(s,.)"))
register_radical(RadicalTerm("bellman", bellman, ("q_t", "a_t", "r_t", "v_t", "terminated", "gamma"),
                             title="Bellman error", formula="|Q(s,a) - (r + gamma Q(s',a'))|"))
register_radical(RadicalTerm("entropy", entropy, ("probs_t",), title="Entropy-based confidence",
                             formula="1 - H(pi(.|s)) / log K"))
register_radical(RadicalTerm(
    "v_norm", v_norm, ("v_t", "v_range"),
    params=(
        ParamSpec("v_min", "optional_float", None, help="lower end of the V range (default: the dataset's minimum V)",
                  below="v_max"),
        ParamSpec("v_max", "optional_float", None, help="upper end of the V range (default: the dataset's maximum V)"),
    ),
    title="V-normalization", formula="(V(s) - V_min) / (V_max - V_min)",
))
register_radical(RadicalTerm(
    "v_goal", v_goal, ("v_t", "terminated", "v_final_success_median"),
    params=(ParamSpec("eps", "float", 1e-3, min=1e-12, max=1e6,
                      help="|V(s_final)| is floored at eps so a final value near 0 stays finite"),
            ParamSpec("final", "choice", "last", choices=V_GOAL_FINALS,
                      help="s_final: last = o_T (the paper's reading); last_nonterminal = o_{T-1} of a terminated"
                           " episode; median_success = the median |V(o_T)| over the dataset's successful episodes"
                           " (a constant: ranks like mean(dQ |V|))")),
    title="V-goal", formula="|V(s) / V(s_final)|",
    report_variants=({"final": "last_nonterminal"}, {"final": "median_success"}),
))
register_radical(RadicalTerm(
    "kl", kl, ("probs_t",),
    params=(
        ParamSpec("reference", "choice", "uniform", choices=KL_REFERENCES, help="reference distribution X over action indices"),
        ParamSpec("eps", "float", 1e-12, min=1e-300, max=1e-3, help="floor on pi inside the log"),
        ParamSpec("sigma", "float", 1.0, min=1e-3, max=1e3, help="gaussian: standard deviation in index units"),
        ParamSpec("rate", "float", 1.0, min=1e-3, max=1e3, help="exponential: decay per index"),
        ParamSpec("alpha", "float", 1.0, min=1e-3, max=1e6, help="dirichlet: base concentration (alpha_k = alpha + k)"),
        ParamSpec("beta_a", "float", 0.5, min=1e-3, max=1e3, help="beta: first shape parameter"),
        ParamSpec("beta_b", "float", 0.5, min=1e-3, max=1e3, help="beta: second shape parameter"),
    ),
    title="KL divergence from a reference", formula="KL(pi(.|s) || X)", primary="reference",
))
