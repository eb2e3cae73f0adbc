"""Fidelity of an importance metric: does it point at the steps and trajectories that matter?

Following StateMask (NeurIPS'23) and EDGE (NeurIPS'21), and METHOD.md "Fidelity of an importance
metric". For each tested episode and each metric:

- **Window test.** The top ``frac`` of the episode's steps by I(s_t, a_t); among them the longest run
  of consecutive steps is the *critical window* [t0, t1] (length l of L). From the exact state at t0
  the actions in the window are replaced by others (at each step one of the K - 1 actions the agent did
  not take, seeded per episode), then the policy plays on, deterministic, to the end. Controls of the
  same length, with the same draws: ``controls`` (K, default 10) windows at random positions, and the
  least-important window. Per episode ``s_e`` = the share of the K controls whose |R' - R| the critical
  window exceeds (a tie counts one half); the metric's window fidelity is the mean of ``s_e`` with a
  bootstrap 95 % interval, 0.5 being chance. StateMask's score
  ``log(l / L) - log(|R' - R| / R_range + 1e-12)`` stays a column, aggregated by its median beside the
  share of windows that changed nothing (its log(1e-12) makes their mean meaningless).
- **Calibration.** Every run scores two more importances through the same window test: a faithful
  reference (ΔQ of the counterfactual Q, estimator ``rollout``) and a random one. Unless the reference
  clears 0.5 and random does not, the run reports "no power on this data" instead of verdicts.
- **Deletion curve.** Randomize the top 0, 5, 10, 20, 40 % of the steps by importance (one branch from
  the first randomized step, every randomized step forced), against the same share chosen at random and
  against as many random steps within the same position deciles (the area against this one is the one
  to read: a branch from an earlier step moves the return more whatever the metric); the return drop
  ``(R - R') / R_range`` per share, and the areas between the curves.
- **Counterfactual worse-rate.** Every alternative action, once, at the top-M critical steps of the
  top-k trajectories; the share of branches that end worse than the original, against M random steps
  of the same trajectories and the top-M critical steps of k random trajectories.
- **Ranking.** The top-k's success against chance (k x the success rate) and the oracle (the top k
  by return; by length where shorter is better).

Every perturbed rollout goes through :func:`xrl_core.engines.jobs.run_branches` (exact state, lockstep
policy batches, worker processes; identical whatever the worker count) and is recorded with its
window, forced actions, seeds and outcome (:meth:`FidelityResult.write_records`), so it can be
replayed (:func:`replay_record`). The maths are pure functions over arrays at the top of this module.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from xrl_core import __version__
from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.counterfactuals.records import DEFAULT_EQUAL_RTOL, alternative_indices, equal_tolerance, null_spec
from xrl_core.data.assets import assets_root
from xrl_core.data.shipped import entry_text, read_shipped
from xrl_core.data.summary import format_share
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory
from xrl_core.engines.jobs import BranchJob, run_branch_jobs, run_branches
from xrl_core.engines.spec import RAW_FORCED, BranchSpec
from xrl_core.envs.spec import EnvSpec, get_env_spec, make_env
from xrl_core.foundations.bounded_json import loads as bounded_loads
from xrl_core.foundations.cache import cache_dir, cache_enabled, content_key, read_json_entry
from xrl_core.foundations.errors import DatasetError, InvalidParameterError, NotReplayableError, ReplayMismatchError
from xrl_core.foundations.io import atomic_path, atomic_write_text
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.params import resolve_params
from xrl_core.metrics import MetricSpec, Scorer, rank_order, report_metrics
from xrl_core.metrics.agent_outputs import action_indices
from xrl_core.metrics.baselines import add_holm, chance_distribution, top_k_figures, versus_chance
from xrl_core.metrics.q_estimators import Q_ESTIMATORS
from xrl_core.metrics.rollout_q import RolloutQ

ProgressFn = Callable[[int, int], None]

DEFAULT_FRAC = 0.1
DEFAULT_EPISODES = 50  # with 10 controls each: the power 200 episodes and one control did not have
DEFAULT_REFERENCE_EPISODES = 25  # the calibration's share of them: its reference plays every step and action
DEFAULT_CONTROLS = 10
DEFAULT_REFERENCE_HORIZON = 50
DELETION_FRACTIONS = (0.0, 0.05, 0.1, 0.2, 0.4)
POSITION_BINS = 10  # the position-matched deletion control draws within deciles of the episode
SCORE_EPS = 1e-12
CHANCE = 0.5  # the window share of an importance that knows nothing
TESTS = ("window", "deletion", "worse_rate")
REFERENCES = ("rollout", "none")
WINDOW_CONDITIONS = ("metric", "random", "least")
DELETION_ORDERS = ("metric", "random", "position")
#: The calibration importances every run scores beside the metrics (xrl_core.explain.fidelity.calibration).
REFERENCE_LABEL = "reference: counterfactual ΔQ"
RANDOM_LABEL = "random importance"
WORSE_CONDITIONS = ("top_steps", "random_steps", "random_trajectories")
CONDITION_LABELS = {
    "metric": "critical window", "random": "random windows", "least": "least-important window",
    "position": "position-matched random steps",
    "top_steps": "top-M critical steps of the top-k", "random_steps": "random steps of the top-k",
    "random_trajectories": "top-M critical steps of k random trajectories",
}
RECORDS_FORMAT = 2  # 2: K random control windows (``control``), actions other than the agent's own, null branches

# Independent random streams per episode, so each draw is the same whatever else is tested.
_STREAM_WINDOW_ACTIONS = 0
_STREAM_WINDOW_POSITION = 1
_STREAM_DELETION_ACTIONS = 2
_STREAM_DELETION_ORDER = 3
_STREAM_WORSE_STEPS = 4
_STREAM_WORSE_TRAJECTORIES = 5
_STREAM_EPISODES = 6
_STREAM_BOOTSTRAP = 7
_STREAM_DELETION_POSITION = 8
_STREAM_RANDOM_IMPORTANCE = 9


# -- the maths: pure functions over arrays ---------------------------------------------------------
def check_frac(frac: float, what: str = "frac") -> float:
    try:
        frac = float(frac)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{what} must be a number in (0, 1]; got {frac!r}") from None
    if not (0.0 < frac <= 1.0):
        raise InvalidParameterError(f"{what} must be in (0, 1] (a share of the episode's steps, e.g. 0.1); got {frac:g}")
    return frac


def window_size(length: int, frac: float) -> int:
    """How many steps the top ``frac`` of an L-step episode holds: ceil(frac * L), between 1 and L."""
    frac = check_frac(frac)
    if length < 1:
        raise InvalidParameterError("an episode without steps has no window")
    # The tolerance keeps 0.1 * 30 at 3 steps, not 4 (floating point gives 3.0000000000000004).
    return int(min(length, max(1, math.ceil(frac * length - 1e-9))))


def min_episode_length(frac: float) -> int:
    """The shortest episode the window test accepts: the top ``frac`` must hold a whole step
    (L >= 1 / frac), and a window must leave room for a control elsewhere (L >= 2)."""
    return max(2, math.ceil(1.0 / check_frac(frac) - 1e-9))


def top_steps(importance_t: np.ndarray, n: int) -> np.ndarray:
    """The ``n`` steps of highest I(s_t, a_t), most important first (ties: the earlier step)."""
    imp = np.asarray(importance_t, np.float64)
    if imp.ndim != 1:
        raise ValueError(f"importance_t must be 1-D, got shape {imp.shape}")
    order = np.lexsort((np.arange(len(imp)), -imp))
    return order[: max(0, int(n))]


def importance_order(importance_t: np.ndarray, tie_order: np.ndarray) -> np.ndarray:
    """Every step, most important first; steps of equal importance in the order of ``tie_order``.

    Where a metric has no preference (often many steps with dQ = 0), its deletion order is the
    random one, so the curve does not favour early steps.
    """
    imp = np.asarray(importance_t, np.float64)
    rank = np.empty(len(imp), np.int64)
    rank[np.asarray(tie_order)] = np.arange(len(imp))
    return np.lexsort((rank, -imp))


def longest_run(steps: Sequence[int], importance_t: np.ndarray) -> tuple[int, int]:
    """The longest run of consecutive steps in ``steps``, as (t0, t1) inclusive.

    Ties: the run with the larger total importance, then the earlier one.
    """
    s = np.unique(np.asarray(steps, np.int64))
    if s.size == 0:
        raise ValueError("no steps to take a run from")
    imp = np.asarray(importance_t, np.float64)
    breaks = np.flatnonzero(np.diff(s) != 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(s) - 1]])
    best = None
    for a, b in zip(starts, ends):
        t0, t1 = int(s[a]), int(s[b])
        key = (t1 - t0 + 1, float(imp[t0:t1 + 1].sum()), -t0)
        if best is None or key > best[0]:
            best = (key, (t0, t1))
    return best[1]


def critical_window(importance_t: np.ndarray, frac: float = DEFAULT_FRAC) -> tuple[int, int]:
    """(t0, t1): the longest run of consecutive steps among the top ``frac`` by importance."""
    imp = np.asarray(importance_t, np.float64)
    return longest_run(top_steps(imp, window_size(len(imp), frac)), imp)


def least_important_window(importance_t: np.ndarray, length: int) -> tuple[int, int]:
    """(t0, t1): the ``length``-step window of lowest total importance (ties: the earliest)."""
    imp = np.asarray(importance_t, np.float64)
    length = int(length)
    if not 1 <= length <= len(imp):
        raise InvalidParameterError(f"a window of {length} steps does not fit an episode of {len(imp)}")
    sums = np.lib.stride_tricks.sliding_window_view(imp, length).sum(axis=1)
    t0 = int(np.argmin(sums))
    return t0, t0 + length - 1


def random_window(episode_length: int, length: int, rng: np.random.Generator) -> tuple[int, int]:
    """(t0, t1): a ``length``-step window at a uniformly random position."""
    if not 1 <= length <= episode_length:
        raise InvalidParameterError(f"a window of {length} steps does not fit an episode of {episode_length}")
    t0 = int(rng.integers(0, episode_length - length + 1))
    return t0, t0 + length - 1


def other_actions(own_t: np.ndarray, offsets: np.ndarray, n_actions: int) -> np.ndarray:
    """Actions that differ from the agent's own at every step: ``(own_t + offset) mod K``, offsets in 1..K-1.

    The same offsets fill every window of an episode, so windows differ by position only, and each
    replacement is uniform over the K - 1 actions the agent did not take (METHOD.md: random means different).
    """
    own = np.asarray(own_t, np.int64)
    off = np.asarray(offsets, np.int64)
    if n_actions < 2:
        raise InvalidParameterError("randomizing a window needs at least two actions to choose from")
    if own.shape != off.shape or np.any((off < 1) | (off >= n_actions)):
        raise ValueError(f"offsets must match the steps and lie in 1..{n_actions - 1}")
    return (own + off) % int(n_actions)


def exceed_share(critical_change: np.ndarray, control_change: np.ndarray) -> np.ndarray:
    """Per episode, the share of its controls whose |dR| the critical window exceeds; a tie counts one half.

    ``critical_change`` (E,), ``control_change`` (E, K) (NaN where a control is missing) -> (E,) in [0, 1].
    """
    c = np.asarray(critical_change, np.float64).reshape(-1, 1)
    k = np.asarray(control_change, np.float64)
    if k.ndim != 2 or k.shape[0] != c.shape[0]:
        raise ValueError(f"controls of shape {k.shape} for {c.shape[0]} episodes")
    ok = ~np.isnan(k)
    wins = np.where(ok, (c > k) + 0.5 * (c == k), 0.0).sum(axis=1)
    n = ok.sum(axis=1)
    return np.divide(wins, n, out=np.full(len(n), np.nan), where=n > 0)


def position_matched_steps(steps: Sequence[int], length: int, rng: np.random.Generator,
                           bins: int = POSITION_BINS) -> np.ndarray:
    """As many random steps as ``steps`` holds in each position bin (decile) of an ``length``-step episode,
    drawn without replacement within that bin: a control that shares the metric's positions but not its choice."""
    s = np.asarray(steps, np.int64)
    if s.size and (s.min() < 0 or s.max() >= length or len(np.unique(s)) != s.size):
        raise ValueError("steps must be distinct and inside the episode")
    which = (np.arange(length) * bins) // max(length, 1)
    out = []
    for b in range(bins):
        need = int(np.sum(which[s] == b)) if s.size else 0
        if need:
            out.append(rng.choice(np.flatnonzero(which == b), size=need, replace=False))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def random_importance(length: int, rng: np.random.Generator) -> np.ndarray:
    """An importance that knows nothing: i.i.d. uniform per step (the calibration's negative control)."""
    return rng.random(int(length))


def power_check(reference: Mapping | None, random: Mapping | None) -> dict:
    """Whether a run could tell a faithful importance from a random one: the reference's window share
    clears chance (its 95 % interval above 0.5) and random's does not. Returns ``{"power": True/False/None,
    "line": sentence}``; None when the reference was not scored."""
    def text(iv):
        return f"{_fmt_share(iv['mean'])} (95% {_fmt_share(iv['low'])}-{_fmt_share(iv['high'])})"

    if not random or random.get("mean") is None:
        return {"power": None, "line": "The test's power was not measured on this run (no calibration)."}
    if not reference or reference.get("mean") is None:
        return {"power": None, "line": (
            "The test's power was not measured on this run: no faithful reference was scored (--reference none);"
            f" a random importance scored {text(random)} against the random windows (50% is chance).")}
    ref_ok = reference["low"] > CHANCE
    random_ok = not (random["low"] > CHANCE or random["high"] < CHANCE)
    if ref_ok and random_ok:
        return {"power": True, "line": (
            f"The test has the power to tell on this data: the faithful reference (counterfactual ΔQ) beats random"
            f" windows in {text(reference)} of comparisons, clear of 50%, and a random importance in {text(random)},"
            f" not ({reference.get('n', '?')} episodes).")}
    why = []
    if not ref_ok:
        why.append(f"the faithful reference (counterfactual ΔQ) beats random windows in only {text(reference)},"
                   " not clear of 50%")
    if not random_ok:
        why.append(f"a random importance scores {text(random)}, away from 50%, so the test itself is biased here")
    return {"power": False, "line": (
        "No power on this data: " + " and ".join(why) + f" ({reference.get('n', '?')} episodes); so this run gives no"
        " verdict on the metrics (test more episodes, or longer ones).")}


def fidelity_score(window_length, episode_length, original_return, perturbed_return, return_range):
    """``log(l / L) - log(|R' - R| / R_range + 1e-12)``, elementwise; lower is better.

    A short window whose randomization moves the return a lot scores low.
    """
    l = np.asarray(window_length, np.float64)
    L = np.asarray(episode_length, np.float64)
    if np.any(l <= 0) or np.any(l > L):
        raise InvalidParameterError("window lengths must be between 1 and the episode length")
    if not return_range > 0:
        raise InvalidParameterError(f"the return range must be positive; got {return_range}")
    change = np.abs(np.asarray(perturbed_return, np.float64) - np.asarray(original_return, np.float64))
    return np.log(l / L) - np.log(change / float(return_range) + SCORE_EPS)


def return_range(returns: np.ndarray) -> float:
    """The dataset's return range (max - min); 1 where every return is the same, so scores stay finite."""
    r = np.asarray(returns, np.float64)
    span = float(np.ptp(r)) if r.size else 0.0
    return span if span > 0 else 1.0


@dataclass(frozen=True)
class Interval:
    """A mean and its 95 % interval over ``n`` values (``None`` when there are none)."""

    mean: float | None
    low: float | None
    high: float | None
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


def bootstrap_mean(x: np.ndarray, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> Interval:
    """The mean of ``x`` and its percentile-bootstrap interval (``n_boot`` resamples, seeded)."""
    x = np.asarray(x, np.float64).ravel()
    if x.size == 0:
        return Interval(None, None, None, 0)
    mean = float(x.mean())
    if x.size == 1 or n_boot < 1:
        return Interval(mean, mean, mean, int(x.size))
    rng = np.random.default_rng([int(seed), _STREAM_BOOTSTRAP])
    means = np.empty(int(n_boot))
    chunk = max(1, 2_000_000 // x.size)  # bounded memory for long inputs
    for start in range(0, int(n_boot), chunk):
        stop = min(int(n_boot), start + chunk)
        means[start:stop] = x[rng.integers(0, x.size, size=(stop - start, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return Interval(mean, float(low), float(high), int(x.size))


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> Interval:
    """A share and its Wilson score interval (95 % by default)."""
    if n <= 0:
        return Interval(None, None, None, 0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return Interval(float(p), float(max(0.0, centre - half)), float(min(1.0, centre + half)), int(n))


def deletion_count(episode_length: int, frac: float) -> int:
    """Steps randomized at share ``frac`` of the deletion curve: 0 at 0, else ceil(frac * L)."""
    return 0 if frac == 0 else window_size(episode_length, frac)


def curve_area(fractions: Sequence[float], metric_drop: np.ndarray, random_drop: np.ndarray) -> np.ndarray:
    """Area between two deletion curves (metric minus random), trapezoid rule over ``fractions``.

    ``metric_drop`` and ``random_drop`` have the fractions on their last axis; the result drops it.
    Positive: randomizing the metric's top steps lowers the return more than random steps.
    """
    f = np.asarray(fractions, np.float64)
    d = np.asarray(metric_drop, np.float64) - np.asarray(random_drop, np.float64)
    if d.shape[-1] != f.size:
        raise ValueError(f"{f.size} fractions but curves with {d.shape[-1]} points")
    return ((d[..., 1:] + d[..., :-1]) / 2.0 * np.diff(f)).sum(axis=-1)


def ranking_baselines(importance: np.ndarray, returns: np.ndarray, lengths: np.ndarray, success: np.ndarray,
                      episode_ids: np.ndarray, k: int, shorter_is_better: bool, seed: int = 0) -> dict:
    """Successes among the metric's top k, against chance (k x success rate) and the oracle
    (the top k by return, ties to the shorter; by length where shorter is better, ties to the higher return);
    ``chance_band`` and ``against_chance``: the 5-95 % band of k random episodes and P(they do at least as
    well), from :mod:`xrl_core.metrics.baselines` (``seed``: its Monte-Carlo draws; ``add_holm`` over the
    metrics adjusts ``p_holm``)."""
    success = np.asarray(success, bool)
    n = len(success)
    k = int(min(k, n))
    ids = np.asarray(episode_ids)
    top = rank_order(importance, ids)[:k]
    returns, lengths = np.asarray(returns, np.float64), np.asarray(lengths, np.int64)
    if shorter_is_better:
        oracle = np.lexsort((ids, -returns, lengths))[:k]
    else:
        oracle = np.lexsort((ids, lengths, -returns))[:k]
    rate = float(success.mean()) if n else 0.0
    chance = chance_distribution(returns, lengths, success, k, seed)
    return {"k": k, "top_k_successes": int(success[top].sum()), "chance_successes": k * rate,
            "oracle_successes": int(success[oracle].sum()), "success_rate": rate,
            "top_k_mean_return": float(returns[top].mean()) if k else None,
            "oracle_mean_return": float(returns[oracle].mean()) if k else None,
            "oracle_by": "length" if shorter_is_better else "return",
            "chance_band": chance.to_dict(), "against_chance": versus_chance(chance, top_k_figures(returns, lengths,
                                                                                                  success, top))}


# -- configuration ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class FidelityConfig:
    """What to test and how; see the module docstring. ``episodes=None`` tests every eligible episode."""

    frac: float = DEFAULT_FRAC
    episodes: int | None = DEFAULT_EPISODES
    seed: int = 0
    fractions: tuple[float, ...] = DELETION_FRACTIONS
    top_k: int = 5
    top_m: int = 5
    n_boot: int = 2000
    equal_tol: float = 1e-6  # a branch ends worse when its return is lower by more than
    equal_rtol: float = DEFAULT_EQUAL_RTOL  # max(equal_tol, equal_rtol x |original return|): xrl explain's rule
    tests: tuple[str, ...] = TESTS
    controls: int = DEFAULT_CONTROLS  # random control windows per episode
    reference: str = "rollout"  # the faithful reference scored beside the metrics: rollout ΔQ, or none
    reference_horizon: int = DEFAULT_REFERENCE_HORIZON  # its Q-estimator's horizon H (0: to the episode's end)
    reference_episodes: int | None = DEFAULT_REFERENCE_EPISODES  # calibrate on a seeded sample of the tested ones

    def validate(self) -> "FidelityConfig":
        check_frac(self.frac, "--frac")
        if not isinstance(self.controls, (int, np.integer)) or not 1 <= self.controls <= 1000:
            raise InvalidParameterError(f"--controls must be a whole number in 1..1000 (default {DEFAULT_CONTROLS});"
                                        f" got {self.controls}")
        if self.reference not in REFERENCES:
            raise InvalidParameterError(f"--reference must be one of {', '.join(REFERENCES)}; got {self.reference!r}")
        if self.reference_episodes is not None and (not isinstance(self.reference_episodes, (int, np.integer))
                                                    or self.reference_episodes < 2):
            raise InvalidParameterError(f"--reference-episodes must be at least 2; got {self.reference_episodes}")
        if not isinstance(self.reference_horizon, (int, np.integer)) or not 0 <= self.reference_horizon <= 100_000:
            raise InvalidParameterError(f"--reference-horizon must be a whole number >= 0 (0: to the end); got"
                                        f" {self.reference_horizon}")
        if self.episodes is not None and (not isinstance(self.episodes, (int, np.integer)) or self.episodes < 1):
            raise InvalidParameterError(f"--episodes must be at least 1; got {self.episodes}")
        if not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**63:
            raise InvalidParameterError(f"--seed must be a whole number in 0..2^63-1; got {self.seed}")
        fr = tuple(float(f) for f in self.fractions)
        if not fr or fr[0] != 0.0 or any(b <= a for a, b in zip(fr, fr[1:])) or fr[-1] > 1.0:
            raise InvalidParameterError(f"deletion fractions must start at 0 and rise to at most 1; got {list(fr)}")
        for name in ("top_k", "top_m"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"--{name.replace('_', '-')} must be at least 1; got {getattr(self, name)}")
        if self.n_boot < 1:
            raise InvalidParameterError(f"n_boot must be at least 1; got {self.n_boot}")
        if not self.equal_tol >= 0:
            raise InvalidParameterError(f"equal_tol must be 0 or more; got {self.equal_tol}")
        if not 0 <= self.equal_rtol < 1:
            raise InvalidParameterError(f"equal_rtol must lie in [0, 1); got {self.equal_rtol}")
        unknown = [t for t in self.tests if t not in TESTS]
        if unknown or not self.tests:
            raise InvalidParameterError(f"unknown test {unknown[0] if unknown else '(none)'!r}; tests: {', '.join(TESTS)}")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fractions"] = [float(f) for f in self.fractions]
        d["tests"] = list(self.tests)
        return d


def parse_metrics(text: "str | Sequence") -> list:
    """``"v_goal,classic"`` or ``"all"`` (every metric, kl once per reference) as MetricSpecs; raises on
    an unknown name, listing the valid ones."""
    items = [m.strip() for m in text.split(",")] if isinstance(text, str) else list(text)
    items = [m for m in items if not (isinstance(m, str) and not m)]
    if not items:
        raise InvalidParameterError("--metrics needs at least one metric, e.g. v_goal,classic (or all)")
    if items == ["all"]:
        return report_metrics()
    specs, seen = [], set()
    for m in items:
        spec = MetricSpec.parse(m)
        if spec.label not in seen:
            seen.add(spec.label)
            specs.append(spec)
    return specs


def select_episodes(dataset, config: FidelityConfig) -> tuple[list[Trajectory], int]:
    """The episodes to test (a seeded sample when the dataset has more than ``config.episodes``) and how
    many were skipped: too short for a window, or without a seed (a perturbed rollout restores the
    episode's states by replay). Raises when none is left."""
    need = min_episode_length(config.frac)
    replayable = [t for t in dataset.trajectories if t.replayable]
    if not replayable:
        raise DatasetError("no episode of this dataset has a recorded seed, and the fidelity tests replay episodes to"
                           " perturb them; use a dataset collected with seeds (xrl collect)")
    eligible = [t for t in replayable if t.length >= need]
    short = len(dataset.trajectories) - len(eligible)
    if not eligible:
        longest = max((t.length for t in dataset.trajectories), default=0)
        raise DatasetError(
            f"no episode of this dataset is long enough for a window of {config.frac:g} of its steps: that needs"
            f" at least {need} steps and the longest has {longest}; raise --frac (e.g. --frac {min(1.0, 2 / max(longest, 2)):g})"
            " or use a dataset of longer episodes"
        )
    if config.episodes is not None and config.episodes < len(eligible):
        rng = np.random.default_rng([int(config.seed), _STREAM_EPISODES])
        keep = np.sort(rng.choice(len(eligible), size=int(config.episodes), replace=False))
        eligible = [eligible[i] for i in keep]
    return eligible, short


def check_inputs(dataset, metrics, config: FidelityConfig) -> tuple[list, list[Trajectory], int]:
    """Everything a user can get wrong, checked before any rollout: (metric specs, episodes, skipped)."""
    config.validate()
    specs = parse_metrics(metrics)
    if len(dataset) == 0:
        raise DatasetError("the dataset holds no episodes; collect some first")
    episodes, short = select_episodes(dataset, config)
    return specs, episodes, short


# -- planning: which perturbed rollouts to play ----------------------------------------------------
@dataclass(frozen=True)
class Probe:
    """One perturbed rollout asked for by one test, for one metric and condition."""

    test: str
    metric: str
    condition: str
    episode_id: int
    spec: object  # xrl_core.engines.spec.BranchSpec
    rng_seed: tuple[int, ...]
    frac: float | None = None
    t0: int = 0
    t1: int = 0
    control: int = -1  # which random control window (0..K-1); -1 for the other conditions


def _rng(*parts: int) -> np.random.Generator:
    return np.random.default_rng([int(p) for p in parts])


def _branch(step: int, forced: Sequence[tuple[int, int]]):
    return BranchSpec(step=int(step), forced=tuple((int(s), int(k)) for s, k in sorted(forced)))


def _offsets(config: FidelityConfig, eid: int, stream: int, length: int, n_actions: int) -> tuple[tuple, np.ndarray]:
    seed = (config.seed, eid, stream)
    return seed, _rng(*seed).integers(1, n_actions, size=length)


def _window_probes(label: str, traj: Trajectory, importance_t: np.ndarray, config: FidelityConfig,
                   n_actions: int, own_t: np.ndarray) -> list[Probe]:
    """The critical window, ``config.controls`` random windows of its length and the least-important one,
    each filled with the same draws of actions other than the agent's own (``own_t``: its action indices)."""
    L = traj.length
    eid = traj.episode_id
    t0, t1 = critical_window(importance_t, config.frac)
    l = t1 - t0 + 1
    act_seed, offsets = _offsets(config, eid, _STREAM_WINDOW_ACTIONS, L, n_actions)
    windows = [("metric", -1, (t0, t1))]
    # Seeded by the length and the control's index only: metrics whose windows have the same length share
    # their controls, which then run once.
    windows += [("random", j, random_window(L, l, _rng(config.seed, eid, _STREAM_WINDOW_POSITION, l, j)))
                for j in range(int(config.controls))]
    windows.append(("least", -1, least_important_window(importance_t, l)))
    probes = []
    for cond, j, (a, b) in windows:
        acts = other_actions(own_t[a:b + 1], offsets[:l], n_actions)
        probes.append(Probe("window", label, cond, eid, _branch(a, [(a + i, acts[i]) for i in range(l)]), act_seed,
                            None, a, b, j))
    return probes


def _deletion_probes(label: str, traj: Trajectory, importance_t: np.ndarray, config: FidelityConfig,
                     n_actions: int, own_t: np.ndarray) -> list[Probe]:
    """The deletion curve's branches: the metric's top share, the same share at random, and as many random
    steps within the same position deciles as the metric's (the control that removes the bias toward early
    steps: a branch from an earlier step moves the return more whatever the metric)."""
    L = traj.length
    eid = traj.episode_id
    act_seed, offsets = _offsets(config, eid, _STREAM_DELETION_ACTIONS, L, n_actions)
    acts = other_actions(own_t, offsets, n_actions)  # the replacement of each step, shared by every order
    random_order = _rng(config.seed, eid, _STREAM_DELETION_ORDER).permutation(L)
    metric_order = importance_order(importance_t, random_order)
    probes = []
    for j, frac in enumerate(config.fractions):
        n = deletion_count(L, frac)
        if n == 0:
            continue  # nothing randomized: the drop is 0 by definition
        chosen = {"metric": np.sort(metric_order[:n]), "random": np.sort(random_order[:n])}
        chosen["position"] = position_matched_steps(chosen["metric"], L,
                                                    _rng(config.seed, eid, _STREAM_DELETION_POSITION, j,
                                                         *chosen["metric"][:64].tolist()))
        for cond, steps in chosen.items():
            probes.append(Probe("deletion", label, cond, eid, _branch(steps[0], [(s, acts[s]) for s in steps]),
                                act_seed, float(frac), int(steps[0]), int(steps[-1])))
    return probes


def _worse_probes(label: str, spec: EnvSpec, traj: Trajectory, steps: Sequence[int], condition: str,
                  rng_seed: tuple) -> list[Probe]:
    out = []
    for t in sorted(int(s) for s in steps):
        for k in alternative_indices(spec, traj.actions[t]):
            out.append(Probe("worse_rate", label, condition, traj.episode_id, _branch(t, [(t, k)]), rng_seed, None, t, t))
        # Each alternative is judged against the null branch (the agent's own action, then the same policy),
        # not the record: a sampled episode continued by the policy's mode already ends elsewhere.
        out.append(Probe("null", label, condition, traj.episode_id, null_spec(spec, traj, t), rng_seed, None, t, t))
    return out


# -- running ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Outcome:
    """A perturbed whole episode: the recorded prefix, then the branch."""

    actions: np.ndarray
    episode_return: float
    length: int
    terminated: bool
    truncated: bool


def _execute(agent, trajs: Mapping[int, Trajectory], probes: Sequence[Probe], policy_source, workers,
             progress: ProgressFn | None, executor=None) -> tuple[dict, dict[int, str]]:
    """Play every distinct branch once, all episodes over one executor; (outcomes by (episode, spec), policy per episode)."""
    per_episode: dict[int, dict] = {}
    for p in probes:
        per_episode.setdefault(p.episode_id, {})[p.spec] = None
    total = sum(len(v) for v in per_episode.values())
    outcomes: dict = {}
    described: dict[int, str] = {}
    if progress:
        progress(0, total)
    jobs, eids = [], []
    for eid, specs in per_episode.items():
        traj = trajs[eid]
        policies = policy_source.for_trajectory(traj) if policy_source is not None else None
        described[eid] = policy_source.describe(traj) if policy_source is not None else "the loaded agent"
        jobs.append(BranchJob(traj, list(specs), policies))
        eids.append(eid)
    results = run_branch_jobs(agent, jobs, workers=workers, progress=progress, executor=executor)
    for eid, job, rollouts in zip(eids, jobs, results):
        traj = job.traj
        for spec, ro in zip(job.specs, rollouts):
            if ro.spec != spec:
                raise RuntimeError("run_branches returned its rollouts out of order")
            prefix_actions = np.asarray(traj.actions[: spec.step])
            acts = np.asarray(ro.actions).reshape((-1,) + prefix_actions.shape[1:])
            # One sum over the whole episode's rewards, as Trajectory.episode_return and replay_record add them.
            ret = float(np.sum(np.concatenate([np.asarray(traj.rewards[: spec.step], np.float64),
                                               np.asarray(ro.rewards, np.float64)])))
            outcomes[(eid, spec)] = Outcome(np.concatenate([prefix_actions, acts.astype(prefix_actions.dtype)]), ret,
                                            int(spec.step + len(acts)), bool(ro.terminated), bool(ro.truncated))
    if progress:
        progress(total, total)
    return outcomes, described


# -- the result ------------------------------------------------------------------------------------
@dataclass
class FidelityResult:
    """Summaries per metric (``metrics``, keyed by label) and one record per perturbed rollout."""

    env_id: str
    dataset: dict
    agent_sha256: str | None
    policy: dict
    config: dict
    metrics: dict
    episodes: list[int]
    skipped_short: int
    elapsed_s: float
    branches: int
    env_steps: int
    records: list[dict] = field(default_factory=list, repr=False)
    #: The same window test of a faithful reference and of a random importance, and whether this run could
    #: tell them apart (:func:`power_check`): ``{"reference": summary, "random": summary, "power", "line", ...}``.
    calibration: dict = field(default_factory=dict)

    def to_dict(self, with_records: bool = False) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "records"}
        if with_records:
            d["records"] = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                            for r in self.records]
        return d

    def write_records(self, path: str | os.PathLike) -> Path:
        """Every perturbed rollout as one Parquet row (atomic write); see :func:`replay_record`."""
        return write_records(self.records, path, self.env_id, {
            "dataset": self.dataset, "agent_sha256": self.agent_sha256, "policy": self.policy, "config": self.config})

    def table_rows(self) -> list[dict]:
        """One flat row per metric (then the calibration's two): window shares with intervals, the StateMask
        score's median, deletion areas, worse-rates."""
        return [summary_row(label, m) for label, m in all_summaries(self.metrics, self.calibration).items()]


def all_summaries(metrics: Mapping[str, Mapping], calibration: Mapping | None) -> dict[str, Mapping]:
    """The metrics' summaries, then the calibration's reference and random importance where they were scored."""
    out = dict(metrics)
    for which, label in (("reference", REFERENCE_LABEL), ("random", RANDOM_LABEL)):
        m = (calibration or {}).get(which)
        if m:
            out[label] = m
    return out


def summary_row(label: str, m: Mapping) -> dict:
    row: dict = {"metric": label}
    w = m.get("window")
    if w:
        row["share_random"] = w["vs_random"]["share"]
        row["share_least"] = w["vs_least"]["share"]
        row["controls"] = w["controls"]
        for cond in WINDOW_CONDITIONS:
            row[f"statemask_median_{cond}"] = w["statemask"]["median"][cond]
            row[f"zero_change_{cond}"] = w["statemask"]["zero_change"][cond]
        row["change_metric"] = w["change"]["metric"]["mean"]
        row["change_random"] = w["change"]["random"]["mean"]
        row["window_length"] = w["window_length"]
    d = m.get("deletion")
    if d:
        row["deletion_area"] = d["area"]
        row["deletion_area_position"] = d["area_position"]
    wr = m.get("worse_rate")
    if wr:
        for cond in WORSE_CONDITIONS:
            row[f"worse_{cond}"] = wr[cond]
    if m.get("ranking"):
        row["ranking"] = m["ranking"]
    row["verdict"] = m.get("verdict")
    return row


def _iv_text(d: Mapping | None, digits: int = 2, share: bool = False) -> str:
    if not d or d.get("mean") is None:
        return "n/a"
    if share:
        return f"{d['mean']:.0%} [{d['low']:.0%}, {d['high']:.0%}]"
    return f"{d['mean']:.{digits}f} [{d['low']:.{digits}f}, {d['high']:.{digits}f}]"


def _num(x, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def table_records(metrics: Mapping[str, Mapping], calibration: Mapping | None = None) -> list[dict]:
    """One row of text per metric, "mean [95% low, high]", for a table a person reads; the calibration's
    reference and random importance last, where they were scored."""
    rows = []
    for label, m in all_summaries(metrics, calibration).items():
        row = {"metric": label}
        w = m.get("window")
        if w:
            row.update({
                "beats random windows": _iv_text(w["vs_random"]["share"], share=True),
                "beats least-important": _iv_text(w["vs_least"]["share"], share=True),
                "StateMask score (median)": _num(w["statemask"]["median"]["metric"]),
                "windows that changed nothing": _fmt_share(w["statemask"]["zero_change"]["metric"]),
                "window length": w["window_length"],
            })
        d = m.get("deletion")
        if d:
            row["deletion area vs position-matched"] = _iv_text(d["area_position"], 3)
            row["deletion area vs random"] = _iv_text(d["area"], 3)
        wr = m.get("worse_rate")
        if wr:
            row.update({f"worse: {CONDITION_LABELS[c]}": _iv_text(wr[c], share=True) for c in WORSE_CONDITIONS})
        b = m.get("ranking")
        if b:
            row["top-k successes"] = f"{b['top_k_successes']}/{b['k']}"
            row["chance"] = f"{b['chance_successes']:.2f}"
            row["oracle"] = f"{b['oracle_successes']}/{b['k']}"
        rows.append(row)
    return rows


def deletion_records(metrics: Mapping[str, Mapping]) -> list[dict]:
    """Long-format deletion curves: metric, order, share randomized, mean drop and its interval."""
    names = {"metric": "by importance", "random": "random", "position": "position-matched"}
    out = []
    for label, m in metrics.items():
        d = m.get("deletion")
        if not d:
            continue
        for order in DELETION_ORDERS:
            for f, iv in zip(d["fractions"], d.get(order) or []):
                out.append({"metric": label, "order": names[order],
                            "share": f, "drop": iv["mean"], "low": iv["low"], "high": iv["high"]})
    return out


def worse_rate_records(metrics: Mapping[str, Mapping]) -> list[dict]:
    """Long-format worse-rates: metric, condition, share of branches worse and its interval."""
    out = []
    for label, m in metrics.items():
        for cond, iv in (m.get("worse_rate") or {}).items():
            out.append({"metric": label, "condition": CONDITION_LABELS[cond], "share": iv["mean"], "low": iv["low"],
                        "high": iv["high"], "branches": iv["n"]})
    return out


def _fmt_share(x: float) -> str:
    return format_share(x)


def verdict_kind(m: Mapping, calibration: Mapping | None = None) -> str:
    """From the window test's share against random windows (0.5 is chance) and its 95 % interval:
    ``faithful`` (clear of chance against the random windows and the least-important one), ``partly``
    (against the random windows only), ``unfaithful`` (clearly below chance), ``unclear``; ``no_power``
    when this run's calibration could not tell a faithful importance from a random one."""
    if calibration and calibration.get("power") is False:
        return "no_power"
    w = m.get("window")
    if not w:
        return "unclear"
    sr, sl = w["vs_random"]["share"], w["vs_least"]["share"]
    if sr["low"] is None:
        return "unclear"
    if sr["low"] > CHANCE:
        return "faithful" if sl["low"] is not None and sl["low"] > CHANCE else "partly"
    if sr["high"] < CHANCE:
        return "unfaithful"
    return "unclear"


def _signed(x: float, digits: int = 3) -> str:
    """``x`` with its sign, and no "-0.000" for a value that rounds to zero."""
    text = f"{x:+.{digits}f}"
    return text[1:] if float(text) == 0 else text


def _share_text(iv: Mapping) -> str:
    return f"{_fmt_share(iv['mean'])} (95% {_fmt_share(iv['low'])}-{_fmt_share(iv['high'])})"


def verdict(label: str, m: Mapping, calibration: Mapping | None = None) -> str:
    """A plain-language sentence from the window test (and the deletion curve when it ran); every number
    it names is the one its verdict rests on."""
    w = m.get("window")
    kind = verdict_kind(m, calibration)
    parts = []
    if w:
        sr, sl = w["vs_random"]["share"], w["vs_least"]["share"]
        k = w["controls"]
        zero = w["statemask"]["zero_change"]["metric"]
        moved = (f"its critical window changes the return more than a random window of the same length in"
                 f" {_share_text(sr)} of comparisons ({k} random windows in each of {sr['n']} episodes; 50% is"
                 f" chance; {_fmt_share(zero)} of its windows changed nothing)")
        if kind == "no_power":
            parts.append(f"On this data, {moved}. This run cannot tell a faithful importance from a random one"
                         f" (see the calibration), so this is no verdict on {label}.")
        elif kind in ("faithful", "partly"):
            least = (f"and more than its least-important window in {_share_text(sl)}: its critical states are ones"
                     " that matter." if kind == "faithful" else
                     f"but not clearly more than its least-important window ({_share_text(sl)}): it finds states"
                     " that matter, yet its low scores are no safer to ignore.")
            parts.append(f"On this data, {moved}, clear of chance, {least}")
        elif kind == "unfaithful":
            parts.append(f"On this data, {moved}, below chance: its critical states are not the ones that matter.")
        else:
            parts.append(f"On this data, {moved}, not clear of chance: no evidence that its critical states matter"
                         " more than others.")
    d = m.get("deletion")
    if d and d.get("area_position", {}).get("mean") is not None and kind != "no_power":
        a, ar = d["area_position"], d["area"]
        # Worded by the return after the change, not by "drop": when the policy that plays on is better
        # than the one that played the episode, every randomization can raise the return.
        where = (f"(the gap between the curves of return drop against share randomized, as a share of the return"
                 f" range: {_signed(a['mean'])}, 95% interval {_signed(a['low'])} to {_signed(a['high'])}; against"
                 f" steps drawn anywhere {_signed(ar['mean'])})")
        window_found = kind in ("faithful", "partly")
        if a["low"] > 0:
            lead = "The deletion test agrees" if window_found else ("The deletion test does find an effect" if w else
                                                                   "The deletion test finds an effect")
            parts.append(f"{lead}: randomizing its top-ranked steps lowers the return more than randomizing as many"
                         f" random steps at the same positions in the episode {where}.")
        elif a["high"] < 0:
            parts.append(f"The deletion test points the other way: randomizing its top-ranked steps leaves a higher"
                         f" return than randomizing as many random steps at the same positions {where}.")
        else:
            lead = "The deletion test does not back this" if window_found else "The deletion test finds no effect either"
            parts.append(f"{lead}: randomizing its top-ranked steps changes the return about as much as randomizing as"
                         f" many random steps at the same positions {where}.")
    return " ".join(parts) if parts else f"No fidelity test was run for {label}."


def overall_sentence(metrics: Mapping[str, Mapping], calibration: Mapping | None = None) -> str:
    """Which metrics pass the window test, in one sentence (after the run's power line, where measured)."""
    power = (calibration or {}).get("line", "")
    scored = [(m["window"]["vs_random"]["share"]["mean"], label) for label, m in metrics.items() if m.get("window")]
    if not scored:
        return power
    if calibration and calibration.get("power") is False:
        return power
    faithful = [label for label, m in metrics.items() if verdict_kind(m, calibration) == "faithful"]
    share, best = scored[max(range(len(scored)), key=lambda i: (scored[i][0], -i))]  # ties: the first listed
    lead = f"{power} " if power else ""
    if len(scored) == 1:  # "None of the 1 metrics ... most often for v_goal" compared it with nothing
        return (f"{lead}{best} {'passes' if faithful else 'does not pass'} the window test against both controls"
                f" here; its critical window beats random windows in {_fmt_share(share)} of comparisons.")
    most = f"the critical window beats random windows most often for {best} ({_fmt_share(share)} of comparisons)."
    if faithful:
        return f"{lead}{len(faithful)} of {len(scored)} metrics pass against both controls here ({', '.join(faithful)}); {most}"
    return f"{lead}None of the {len(scored)} metrics passes against both controls here; {most}"


# -- the whole run ---------------------------------------------------------------------------------
def run_fidelity(agent, dataset, metrics, config: FidelityConfig = FidelityConfig(), scorer=None,
                 policy: str | None = None, workers: int | None = None, progress: ProgressFn | None = None,
                 q_estimator: str = "tabular", q_params: Mapping | None = None, executor=None,
                 reference_progress: ProgressFn | None = None,
                 episode_ids: Sequence[int] | None = None) -> FidelityResult:
    """Every fidelity test of ``config.tests`` for every metric of ``metrics`` on ``dataset``.

    ``metrics``: names (``"v_goal,classic"``, ``"all"``) or MetricSpecs. ``policy``: who plays after a
    perturbation, a :class:`xrl_core.counterfactuals.policies.PolicySource` or a choice as
    :func:`xrl_core.counterfactuals.policies.resolve_policy_source` takes it (None: the policy that played each
    episode where the dataset has checkpoints, else the loaded agent). ``progress`` gets
    (branches done, branches in all). ``executor`` (:mod:`xrl_core.engines.executors`; default: local with
    ``workers`` processes) runs the rollouts and the lookahead estimator's branches: same results.
    ``reference_progress`` gets (branches done, in all) of the calibration's reference (counterfactual ΔQ),
    which plays first. ``episode_ids``: test exactly these episodes (each must be eligible) instead of
    ``config.episodes``' seeded sample.
    """
    started = time.perf_counter()
    specs, episodes, short = check_inputs(dataset, metrics, config)
    if episode_ids is not None:
        wanted = [int(i) for i in episode_ids]

        eligible = {t.episode_id: t for t in select_episodes(dataset, replace(config, episodes=None))[0]}
        missing = [i for i in wanted if i not in eligible]
        if missing:
            raise InvalidParameterError(f"episode {missing[0]} cannot be tested (not in the dataset, too short or"
                                        " without a seed)")
        episodes = [eligible[i] for i in wanted]
    env = get_env_spec(dataset.env_id)
    if scorer is None:
        scorer = Scorer(agent, dataset, q_estimator, q_params, executor=executor)
    source = policy if hasattr(policy, "for_trajectory") else resolve_policy_source(agent, dataset, policy)
    for traj in episodes:
        source.check(traj)  # an episode whose acting policy is unknown fails now, not after hours of rollouts
    # The worse-rate and the ranking need every episode scored; the window and deletion tests only the tested
    # ones, which is what makes a branching estimator (lookahead, rollout) affordable here.
    whole = "worse_rate" in config.tests or scorer.estimator.obs_only
    if whole:
        scores = {spec.label: scorer.score_dataset(spec) for spec in specs}
        step_imp = {label: {s.episode_id: np.asarray(s.importance, np.float64) for s in ds.scores}
                    for label, ds in scores.items()}
    else:
        if hasattr(scorer.estimator, "q_trajectories"):
            scorer.estimator.q_trajectories(list(episodes))  # one engine run for all, then cached per episode
        scores = {spec.label: None for spec in specs}
        step_imp = {spec.label: {t.episode_id: np.asarray(scorer.score_trajectory(t, spec).importance, np.float64)
                                 for t in episodes} for spec in specs}
    by_id = {t.episode_id: t for t in dataset.trajectories}
    r_range = return_range(dataset.returns())

    own = {t.episode_id: action_indices(env, t.actions) for t in episodes}
    probes: list[Probe] = []
    for traj in episodes:
        eid = traj.episode_id
        for label in scores:
            imp = step_imp[label][eid]
            if "window" in config.tests:
                probes += _window_probes(label, traj, imp, config, env.n_actions, own[eid])
            if "deletion" in config.tests:
                probes += _deletion_probes(label, traj, imp, config, env.n_actions, own[eid])
    ranking: dict[str, dict] = {}
    if "worse_rate" in config.tests:
        ids = np.array([t.episode_id for t in dataset.trajectories])
        k = min(config.top_k, len(ids))
        random_trajs = _rng(config.seed, _STREAM_WORSE_TRAJECTORIES).choice(len(ids), size=k, replace=False)
        for label, ds in scores.items():
            top = [r.episode_id for r in ds.top(k)]
            for eid in top:
                traj = by_id[eid]
                m = min(config.top_m, traj.length)
                probes += _worse_probes(label, env, traj, top_steps(step_imp[label][eid], m), "top_steps", ())
                seed_parts = (config.seed, eid, _STREAM_WORSE_STEPS)
                steps = _rng(*seed_parts).choice(traj.length, size=m, replace=False)
                probes += _worse_probes(label, env, traj, steps, "random_steps", seed_parts)
            for i in random_trajs:
                traj = dataset.trajectories[int(i)]
                m = min(config.top_m, traj.length)
                probes += _worse_probes(label, env, traj, top_steps(step_imp[label][traj.episode_id], m),
                                        "random_trajectories", (config.seed, _STREAM_WORSE_TRAJECTORIES))
        # The window and deletion tests skip episodes without a seed; the worse-rate's trajectories are the
        # ranking's, so one of them without a seed is refused here, before any rollout, with what to do instead.
        unseeded = sorted({p.episode_id for p in probes if p.test == "worse_rate" and not by_id[p.episode_id].replayable})
        if unseeded:
            raise NotReplayableError(
                f"episode {unseeded[0]}{f' (and {len(unseeded) - 1} more)' if len(unseeded) > 1 else ''} is one of the"
                f" trajectories the worse-rate branches (a metric's top {k}, or the {k} random ones) but has no recorded"
                " reset seed, so it cannot be branched; run the other tests (--tests window,deletion skip such"
                " episodes) or use a dataset whose episodes carry their seeds")
    # The calibration: a faithful reference (counterfactual ΔQ) and a random importance go through the same
    # window test, so the run can say whether it could tell a faithful importance from a random one.
    calibration_imp: dict[str, dict[int, np.ndarray]] = {}
    calibrated = calibration_episodes(episodes, config)
    if "window" in config.tests:
        calibration_imp[RANDOM_LABEL] = {t.episode_id: random_importance(t.length, _rng(config.seed, t.episode_id,
                                                                                     _STREAM_RANDOM_IMPORTANCE))
                                         for t in calibrated}
        if config.reference == "rollout":
            calibration_imp[REFERENCE_LABEL] = reference_importance(agent, dataset, calibrated, config, source,
                                                                    executor=executor, progress=reference_progress)
    for traj in calibrated:
        for label, imps in calibration_imp.items():
            probes += _window_probes(label, traj, imps[traj.episode_id], config, env.n_actions, own[traj.episode_id])
    for label, ds in scores.items():
        if ds is None:
            continue  # only the tested episodes were scored: no ranking of the dataset
        ranking[label] = ranking_baselines(ds.importance, ds.returns, ds.lengths, ds.success, ds.episode_ids,
                                           config.top_k, env.shorter_is_better)

    add_holm({label: r.get("against_chance") for label, r in ranking.items()})  # over the metrics of this run

    outcomes, described = _execute(agent, by_id, probes, source, workers, progress, executor)
    nulls = {(p.episode_id, p.t0): outcomes[(p.episode_id, p.spec)] for p in probes if p.test == "null"}
    records = [_record(p, by_id[p.episode_id], outcomes[(p.episode_id, p.spec)], r_range, described[p.episode_id],
                       config, env, nulls.get((p.episode_id, p.t0)) if p.test == "worse_rate" else None)
               for p in probes]
    tested = [t.episode_id for t in episodes]
    summaries = summarize(records, list(scores), config, tested, r_range)
    calibration = calibration_summary(summarize(records, list(calibration_imp), config,
                                                [t.episode_id for t in calibrated], r_range), config)
    for label in summaries:
        summaries[label]["ranking"] = ranking.get(label)
        summaries[label]["verdict"] = verdict(label, summaries[label], calibration)
    distinct = {(o_key[0], o_key[1]) for o_key in outcomes}
    return FidelityResult(
        env_id=env.id,
        dataset={"path": str(dataset.path) if getattr(dataset, "path", None) else None, "kind": dataset.kind,
                 "episodes": len(dataset), "content_key": dataset.content_key(), "return_range": r_range,
                 "success_rate": float(np.mean([env.is_success(t.episode_return, t.terminated)
                                                for t in dataset.trajectories]))},
        agent_sha256=getattr(agent, "sha256", None),
        policy={"choice": source.kind, "description": policy_sentence(source, episodes),
                "descriptions": sorted(set(described.values()))[:20]},
        config={**config.to_dict(), "q_estimator": scorer.estimator.record()},
        metrics=summaries,
        episodes=[t.episode_id for t in episodes],
        skipped_short=short,
        elapsed_s=round(time.perf_counter() - started, 3),
        branches=len(distinct),
        env_steps=int(sum(o.length - k[1].step for k, o in outcomes.items())),
        records=records,
        calibration=calibration,
    )


def calibration_summary(summaries: Mapping[str, Mapping], config: FidelityConfig) -> dict:
    """The calibration's window summaries and the run's power line (:func:`power_check`)."""
    ref = (summaries.get(REFERENCE_LABEL) or {}).get("window")
    rnd = (summaries.get(RANDOM_LABEL) or {}).get("window")
    out = power_check(ref["vs_random"]["share"] if ref else None, rnd["vs_random"]["share"] if rnd else None)
    out["reference_q"] = ({"estimator": "rollout", "horizon": int(config.reference_horizon), "metric": "classic"}
                          if config.reference == "rollout" else None)
    scored = (summaries.get(RANDOM_LABEL) or {}).get("window")
    out["episodes"] = scored["vs_random"]["share"]["n"] if scored else 0
    if REFERENCE_LABEL in summaries:
        out["reference"] = dict(summaries[REFERENCE_LABEL])
    if RANDOM_LABEL in summaries:
        out["random"] = dict(summaries[RANDOM_LABEL])
    return out


def calibration_episodes(episodes: Sequence[Trajectory], config: FidelityConfig) -> list[Trajectory]:
    """The tested episodes the calibration scores: all of them, or a seeded sample of
    ``config.reference_episodes`` (the reference plays every action at every step, the costliest part)."""
    n = config.reference_episodes
    if n is None or n >= len(episodes):
        return list(episodes)
    keep = np.sort(_rng(config.seed, _STREAM_RANDOM_IMPORTANCE).choice(len(episodes), size=int(n), replace=False))
    return [episodes[i] for i in keep]


def reference_importance(agent, dataset, episodes: Sequence[Trajectory], config: FidelityConfig, source=None,
                         executor=None, progress: ProgressFn | None = None) -> dict[int, np.ndarray]:
    """The faithful reference of the calibration: per tested episode, ΔQ_t = max_a Q - min_a Q of the
    counterfactual Q (Q-estimator ``rollout``: each action forced at the exact state of step t, then
    ``source``, the policy that plays on after a perturbation, its mode, for ``config.reference_horizon``
    steps plus gamma^H V). It points where one action changes the return a lot, by construction. All
    episodes' branches are one engine run; the Q's are cached by content."""
    estimator = RolloutQ({"horizon": int(config.reference_horizon)}, policy_source=source)
    estimator.executor = executor
    estimator.fit(agent, dataset)
    qs = estimator.q_trajectories(list(episodes), progress)
    return {t.episode_id: (q.max(axis=1) - q.min(axis=1)).astype(np.float64) for t, q in zip(episodes, qs)}


def reference_cost(episodes: Sequence[Trajectory], n_actions: int, config: FidelityConfig) -> int:
    """Env steps the reference's branches play at most: every step, every action, ``reference_horizon`` steps
    each (to the end of the episode where the horizon is 0)."""
    h = int(config.reference_horizon)
    return int(sum(sum(min(h, t.length - s) if h else t.length - s for s in range(t.length)) * n_actions
                   for t in episodes))


def policy_sentence(source, episodes: Sequence[Trajectory]) -> str:
    """Who plays on after a perturbation, for the tested episodes as a whole."""
    in_training = sum(t.collected_at_timestep != FROZEN_POLICY for t in episodes)
    if source.kind == "episode":
        return ("After a perturbation the policy that played the episode plays on (its training checkpoint, or the"
                " final agent for its own episodes).")
    who = f"another agent, {source.other.path.name}," if source.kind == "file" else "the final agent"
    if in_training:
        return (f"After a perturbation {who} plays on, while {in_training} of the {len(episodes)} episodes were played"
                " during training by earlier policies: the return moves even without a perturbation (the controls"
                " share that shift, so the comparisons with them stay fair).")
    if source.recorded_by_another_agent():
        who = who if source.kind == "file" else f"the loaded agent, {getattr(source.agent.path, 'name', 'made in memory')},"
        return (f"After a perturbation {who} plays on, while another agent (sha256 {str(source.dataset_agent_sha256)[:12]})"
                " recorded the episodes: the return moves even without a perturbation (the controls share that"
                " shift, so the comparisons with them stay fair).")
    return f"After a perturbation {who} plays on; the final agent played every tested episode."


def _record(p: Probe, traj: Trajectory, o: Outcome, r_range: float, policy: str, config: FidelityConfig,
            env: EnvSpec, null: Outcome | None = None) -> dict:
    """One record per probe. A worse-rate alternative is judged against ``null``, the null branch of its step
    (its return and length are recorded beside it); without one, against the recorded episode."""
    R, L = traj.episode_return, traj.length
    forced = p.spec.forced
    rec = {
        "test": p.test, "metric": p.metric, "condition": p.condition, "episode_id": int(p.episode_id),
        "seed": int(traj.seed), "rng_seed": [int(x) for x in p.rng_seed],
        "frac": p.frac, "t0": int(p.t0), "t1": int(p.t1), "control": int(p.control), "branch_step": int(p.spec.step),
        "window_length": int(p.t1 - p.t0 + 1) if p.test == "window" else len(forced),
        # A raw continuous action (a null branch's recorded one) is written as RAW_FORCED; ``actions`` holds it.
        "forced_steps": [int(s) for s, _ in forced],
        "forced_actions": [RAW_FORCED if isinstance(k, tuple) else int(k) for _, k in forced],
        "original_return": float(R), "original_length": int(L),
        "perturbed_return": o.episode_return, "perturbed_length": o.length,
        "terminated": o.terminated, "truncated": o.truncated, "policy": policy, "actions": o.actions,
        "null_return": None if null is None else float(null.episode_return),
        "null_length": None if null is None else int(null.length),
    }
    if p.test == "null":
        rec["score"] = 0.0  # the reference of its step's alternatives, not a test outcome
    elif p.test == "window":
        rec["score"] = float(fidelity_score(rec["window_length"], L, R, o.episode_return, r_range))
    elif p.test == "deletion":
        rec["score"] = float((R - o.episode_return) / r_range)
    else:
        # "Worse" as xrl explain counts a deterministic rollout (one rule): lower than the null branch's return
        # by more than the near-tie tolerance; where shorter is better a tie in return goes by length.
        ref_r, ref_l = (R, L) if null is None else (null.episode_return, null.length)
        tol = equal_tolerance({"equal_tol": config.equal_tol, "equal_rtol": config.equal_rtol}, ref_r)
        worse = o.episode_return < ref_r - tol
        if env.shorter_is_better and abs(o.episode_return - ref_r) <= tol:
            worse = o.length > ref_l
        rec["score"] = float(worse)
    return rec


def summarize(records: Sequence[Mapping], labels: Sequence[str], config: FidelityConfig,
              episode_ids: Sequence[int], r_range: float) -> dict[str, dict]:
    """Per metric: the window test, deletion curve and worse-rates, with intervals, from the records.

    ``r_range`` is the dataset's return range the scores were normalized by.
    """
    pd = lazy_import("pandas")

    df = pd.DataFrame([{k: v for k, v in r.items() if k not in ("actions", "forced_steps", "forced_actions", "rng_seed")}
                       for r in records])
    out: dict[str, dict] = {}
    boot = dict(n_boot=config.n_boot, seed=config.seed)
    for label in labels:
        m: dict = {}
        sub = df[df["metric"] == label] if len(df) else df
        win = sub[sub["test"] == "window"] if len(sub) else sub
        if len(win):
            m["window"] = _window_summary(win, episode_ids, r_range, boot)
        dele = sub[sub["test"] == "deletion"] if len(sub) else sub
        if len(dele):
            fr = [float(f) for f in config.fractions]
            curves = {}
            for order in DELETION_ORDERS:
                mat = np.zeros((len(episode_ids), len(fr)))
                o = dele[dele["condition"] == order]
                for j, f in enumerate(fr):
                    if f == 0:
                        continue
                    col = o[np.isclose(o["frac"].astype(float), f)].set_index("episode_id").reindex(episode_ids)
                    mat[:, j] = col["score"].to_numpy()
                curves[order] = mat
            m["deletion"] = {
                "fractions": fr,
                **{order: [bootstrap_mean(curves[order][:, j], **boot).to_dict() for j in range(len(fr))]
                   for order in DELETION_ORDERS},
                "area": bootstrap_mean(curve_area(fr, curves["metric"], curves["random"]), **boot).to_dict(),
                # The one to read: the control shares the metric's positions in the episode.
                "area_position": bootstrap_mean(curve_area(fr, curves["metric"], curves["position"]), **boot).to_dict(),
            }
        wr = sub[sub["test"] == "worse_rate"] if len(sub) else sub
        if len(wr):
            m["worse_rate"] = {}
            for cond in WORSE_CONDITIONS:
                c = wr[wr["condition"] == cond]
                iv = wilson_interval(int(c["score"].sum()), len(c)).to_dict()
                iv["trajectories"] = int(c["episode_id"].nunique())
                m["worse_rate"][cond] = iv
        out[label] = m
    return out


def _window_summary(win, episode_ids: Sequence[int], r_range: float, boot: dict) -> dict:
    """The window test of one metric from its records: per episode the share of the K random windows whose
    |dR| the critical window exceeds (ties half), its mean over episodes with a bootstrap interval; the
    same against the least-important window; the StateMask score's median and the share of windows that
    changed nothing, per condition."""
    win = win.assign(change=np.abs(win["perturbed_return"] - win["original_return"]) / r_range)
    crit = win[win["condition"] == "metric"].set_index("episode_id").reindex(episode_ids)
    least = win[win["condition"] == "least"].set_index("episode_id").reindex(episode_ids)
    rand = win[win["condition"] == "random"]
    controls = int(rand["control"].max()) + 1 if len(rand) else 0
    k_mat = (rand.pivot(index="episode_id", columns="control", values="change").reindex(episode_ids)
             .reindex(columns=range(controls)).to_numpy() if controls else np.full((len(episode_ids), 1), np.nan))
    c = crit["change"].to_numpy()
    s_random = exceed_share(c, k_mat)
    s_least = exceed_share(c, least["change"].to_numpy()[:, None])
    statemask = {"median": {}, "zero_change": {}}
    change = {}
    for cond in WINDOW_CONDITIONS:
        rows = win[win["condition"] == cond]
        statemask["median"][cond] = float(np.median(rows["score"])) if len(rows) else None
        statemask["zero_change"][cond] = float(np.mean(rows["change"] == 0)) if len(rows) else None
        # Per episode first (the mean over its controls), so each episode weighs the same.
        per_episode = rows.groupby("episode_id")["change"].mean().reindex(episode_ids).to_numpy()
        change[cond] = bootstrap_mean(per_episode[~np.isnan(per_episode)], **boot).to_dict()
    ok = ~np.isnan(s_random)
    return {
        "controls": controls,
        "vs_random": {"share": bootstrap_mean(s_random[ok], **boot).to_dict(),
                      "ties": float(np.mean([np.mean(k_mat[i][~np.isnan(k_mat[i])] == c[i]) for i in np.flatnonzero(ok)]))
                      if ok.any() else 0.0},
        "vs_least": {"share": bootstrap_mean(s_least[~np.isnan(s_least)], **boot).to_dict(),
                     "ties": float(np.mean(least["change"].to_numpy() == c)) if len(c) else 0.0},
        "statemask": statemask,
        "change": change,
        "window_length": float(crit["window_length"].mean()),
        "window_share": float((crit["window_length"] / crit["original_length"]).mean()),
    }


# -- records: Parquet out, replay ------------------------------------------------------------------
RECORD_COLUMNS = ("test", "metric", "condition", "episode_id", "seed", "rng_seed", "frac", "t0", "t1", "control",
                  "branch_step", "window_length", "forced_steps", "forced_actions", "original_return",
                  "original_length", "perturbed_return", "perturbed_length", "terminated", "truncated", "score",
                  "policy", "actions", "null_return", "null_length")


def _list_array(values: Sequence, dtype):
    """A list<...> Arrow column from equal-rank arrays without going through Python lists element by element."""
    arrays = [np.asarray(v) for v in values]
    offsets = np.zeros(len(arrays) + 1, np.int32)
    offsets[1:] = np.cumsum([len(a) for a in arrays])
    if arrays and arrays[0].ndim == 2:
        dim = arrays[0].shape[1]
        flat = np.concatenate([a.reshape(-1, dim) for a in arrays]).astype(dtype) if arrays else np.zeros((0, dim))
        inner = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), dim)
        return pa.ListArray.from_arrays(pa.array(offsets), inner)
    flat = np.concatenate([a.ravel() for a in arrays]).astype(dtype) if arrays else np.zeros(0, dtype)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat))


def write_records(records: Sequence[Mapping], path: str | os.PathLike, env_id: str, meta: Mapping) -> Path:
    """One row per perturbed rollout (columns :data:`RECORD_COLUMNS`), file metadata under ``xrl_fidelity``."""
    spec = get_env_spec(env_id)
    cols = {}
    for name in RECORD_COLUMNS:
        vals = [r[name] for r in records]
        if name == "actions":
            cols[name] = _list_array(vals, np.float32 if spec.is_continuous else np.int64)
        elif name in ("forced_steps", "forced_actions", "rng_seed"):
            cols[name] = _list_array(vals, np.int64)
        elif name in ("frac", "null_return"):
            cols[name] = pa.array(vals, pa.float64())
        elif name == "null_length":
            cols[name] = pa.array(vals, pa.int64())
        else:
            cols[name] = pa.array(vals)
    table = pa.table(cols)
    info = {"format": RECORDS_FORMAT, "env_id": env_id, "xrl_version": __version__, **meta}
    table = table.replace_schema_metadata({b"xrl_fidelity": json.dumps(info, default=str).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def read_records(path: str | os.PathLike) -> tuple[list[dict], dict]:
    """(rows, metadata) of a file written by :func:`write_records`."""
    try:
        table = pq.read_table(path)
    except Exception as exc:
        raise DatasetError(f"{path} is not a readable fidelity record file ({type(exc).__name__})") from None
    raw = (table.schema.metadata or {}).get(b"xrl_fidelity")
    if raw is None:
        raise DatasetError(f"{path} is not a fidelity record file (written by `xrl fidelity --out`)")

    try:
        return table.to_pylist(), bounded_loads(raw)
    except ValueError as exc:  # JSONBoundError among them: nesting no record file has
        raise DatasetError(f"{path}: its xrl_fidelity metadata is not readable JSON ({exc}); the file is corrupt") from None


def replay_record(record: Mapping, env_id: str, check: bool = True) -> dict:
    """Play a recorded perturbed episode again from its reset seed and its whole action sequence.

    Needs no agent: the record holds every action the env took. With ``check``, a return, length or
    ending that differs from the recorded one raises :class:`ReplayMismatchError`.
    """
    spec = get_env_spec(env_id)
    env = make_env(env_id)
    try:
        env.reset(seed=int(record["seed"]))
        rewards, terminated, truncated = [], False, False
        for a in record["actions"]:
            action = np.asarray(a, np.float32) if spec.is_continuous else int(a)
            _, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            if terminated or truncated:
                break
    finally:
        env.close()
    total, n = float(np.sum(np.asarray(rewards, np.float64))), len(rewards)
    out = {"return": total, "length": n, "terminated": bool(terminated), "truncated": bool(truncated)}
    if check and (n != int(record["perturbed_length"]) or total != float(record["perturbed_return"])
                  or (out["terminated"], out["truncated"]) != (bool(record["terminated"]), bool(record["truncated"]))):
        raise ReplayMismatchError(
            f"episode {record['episode_id']} ({record['test']}, {record['metric']}, {record['condition']}) replays to"
            f" return {total} in {n} steps, recorded {record['perturbed_return']} in {record['perturbed_length']};"
            " the env version differs from the one that recorded it"
        )
    return out


def rerun_record(agent, traj: Trajectory, record: Mapping, policy=None) -> dict:
    """Play a recorded perturbation again through the policy: restore ``branch_step`` of ``traj``, force the
    recorded actions, let the policy (a PolicySource, a choice, or None for the default) play on.

    Checks that the policy takes the recorded actions and reaches the recorded return; a difference
    raises :class:`ReplayMismatchError` (another agent, checkpoint or library version).
    """
    if int(record["episode_id"]) != traj.episode_id or int(record["seed"]) != traj.seed:
        raise InvalidParameterError(f"the record is of episode {record['episode_id']}, not {traj.episode_id}")
    source = policy if hasattr(policy, "for_trajectory") else resolve_policy_source(agent, _OneEpisode(traj), policy)
    spec = _branch(int(record["branch_step"]), list(zip(record["forced_steps"], record["forced_actions"])))
    (ro,) = run_branches(agent, traj, [spec], policies=source.for_trajectory(traj), workers=1)
    prefix = np.asarray(traj.actions[: spec.step])
    actions = np.concatenate([prefix, np.asarray(ro.actions).reshape((-1,) + prefix.shape[1:]).astype(prefix.dtype)])
    ret = float(np.sum(np.concatenate([np.asarray(traj.rewards[: spec.step], np.float64),
                                       np.asarray(ro.rewards, np.float64)])))
    same = (np.array_equal(actions, np.asarray(record["actions"], actions.dtype).reshape(actions.shape))
            if len(actions) == len(record["actions"]) else False)
    if not same or ret != float(record["perturbed_return"]):
        raise ReplayMismatchError(
            f"episode {traj.episode_id} ({record['test']}, {record['metric']}, {record['condition']}): the policy now"
            f" reaches return {ret} in {len(actions)} steps, recorded {record['perturbed_return']} in"
            f" {record['perturbed_length']}; pass the agent (and --policy) that made the records")
    return {"return": ret, "length": int(len(actions)), "terminated": ro.terminated, "truncated": ro.truncated}


@dataclass
class _OneEpisode:
    """Just enough of a dataset for :func:`resolve_policy_source` when one trajectory is given."""

    traj: Trajectory
    has_checkpoints: bool = False
    agent_sha256: str | None = None
    path: Path | None = None
    metadata: dict = field(default_factory=dict)

    @property
    def trajectories(self) -> list[Trajectory]:
        return [self.traj]


# -- stored results (the dashboard's precomputed and cached runs) ---------------------------------
def result_key(agent_sha256: str | None, dataset_content_key: str, metrics: Sequence[str], config: FidelityConfig,
               policy: str | None, q_estimator: str = "tabular", q_params: Mapping | None = None) -> str:
    """Everything a fidelity result depends on, hashed; the xrl version included."""
    # Resolved, so "the defaults" and the defaults written out give the same key.
    q = resolve_params(Q_ESTIMATORS[q_estimator].PARAMS, q_params, f"Q-estimator {q_estimator!r}")
    q = {k: list(v) if isinstance(v, tuple) else v for k, v in q.items()}
    return content_key("fidelity-v2", __version__, agent_sha256, dataset_content_key, [str(m) for m in metrics],
                       config.to_dict(), policy, q_estimator, q)


NAMESPACE = "fidelity"  # of the cache entries and of the shipped results (assets/fidelity/)


def _finite_or_none(x) -> bool:
    return x is None or (isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x))


def _check_numbers(value, where: str = "", share: bool = False, plain_share: bool = False) -> None:
    """Every number finite (or null); every interval ``{mean, low, high}`` ordered; shares in [0, 1]."""
    if isinstance(value, dict):
        if {"mean", "low", "high"} <= value.keys():
            ends = (value["low"], value["mean"], value["high"])
            if not all(_finite_or_none(x) for x in ends):
                raise ValueError(f"{where}: an interval holds a value that is not a finite number")
            lo, mid, hi = ends
            if None not in ends and not lo - 1e-9 <= mid <= hi + 1e-9:
                raise ValueError(f"{where}: its interval is not ordered (low <= mean <= high)")
            if share and any(x is not None and not -1e-9 <= x <= 1 + 1e-9 for x in ends):
                raise ValueError(f"{where}: a share outside [0, 1]")
            n = value.get("n", 0)
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
                raise ValueError(f"{where}: n is not a count")
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: a key is not a string")
            _check_numbers(v, f"{where}.{k}", share or k in ("share", "worse_rate"), plain_share or k == "zero_change")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_numbers(v, f"{where}[{i}]", share)
    elif isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where}: not a finite number")
    elif plain_share and isinstance(value, (int, float)) and not -1e-9 <= value <= 1 + 1e-9:
        raise ValueError(f"{where}: a share outside [0, 1]")


def check_payload(d, key: str, agent_sha256: str | None = None, dataset_content_key: str | None = None) -> dict:
    """A stored fidelity result's schema (ValueError naming the first problem): it answers ``key`` (and the
    agent and dataset, when given), its numbers are finite with ordered intervals and shares in [0, 1], and
    the sentences and tables this version writes from it can be made."""
    if not isinstance(d, dict):
        raise ValueError("the payload is not an object")
    if d.get("key") != key:
        raise ValueError("the payload answers another key")
    if agent_sha256 is not None and d.get("agent_sha256") != agent_sha256:
        raise ValueError("the payload is of another agent")
    dataset = d.get("dataset")
    if not isinstance(dataset, dict) or not isinstance(dataset.get("content_key"), str):
        raise ValueError("the payload names no dataset")
    if dataset_content_key is not None and dataset["content_key"] != dataset_content_key:
        raise ValueError("the payload is of another dataset")
    metrics, calibration = d.get("metrics"), d.get("calibration")
    if not isinstance(metrics, dict) or not metrics or not all(isinstance(m, dict) for m in metrics.values()):
        raise ValueError("the payload holds no metric summaries")
    if calibration is not None and not isinstance(calibration, dict):
        raise ValueError("its calibration is not an object")
    _check_numbers({"metrics": metrics, "calibration": calibration or {}})
    try:  # what every reader makes of it: the power line, sentences, tables
        c = dict(calibration or {})
        if c:
            c.update(power_check((c.get("reference") or {}).get("window", {}).get("vs_random", {}).get("share"),
                                 (c.get("random") or {}).get("window", {}).get("vs_random", {}).get("share")))
        for label, m in metrics.items():
            verdict(label, m, c), verdict_kind(m, c)
        table_records(metrics, c), deletion_records(metrics), worse_rate_records(metrics)
        for label, m in all_summaries(metrics, c).items():
            summary_row(label, m)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise ValueError(f"its summaries lack a field the report reads ({type(e).__name__}: {str(e)[:60]})") from None
    return d


def _validator(key: str, agent_sha256: str | None, dataset_content_key: str | None):
    def validate(d) -> bool:
        check_payload(d, key, agent_sha256, dataset_content_key)
        return True

    return validate


def _shipped_path(key: str) -> Path:
    return assets_root() / "fidelity" / f"{key}.json"


def stored_result(key: str, agent_sha256: str | None = None, dataset_content_key: str | None = None) -> dict | None:
    """A summary stored under ``key`` (the user's cache first, then ``assets/fidelity/``), or None.

    Both are verified cache entries (:mod:`xrl_core.foundations.cache`: namespace, key, sha256 and size) whose payload
    passes :func:`check_payload` (the same key and, when given, the same agent and dataset). A cache entry
    that fails is removed; a shipped one is ignored and reported (:func:`xrl_core.data.shipped.take_problems`),
    never removed.
    """
    validate = _validator(key, agent_sha256, dataset_content_key)
    d = None
    if cache_enabled():
        d = read_json_entry(cache_dir() / NAMESPACE / f"{key}.json", NAMESPACE, key, validate)
    if d is None:
        d = read_shipped(_shipped_path(key), NAMESPACE, key, validate)
    if d is None:
        return None
    # The numbers are stored; the sentences are written by the code as it is now.
    calibration = d.get("calibration") or {}
    if calibration:
        calibration.update(power_check((calibration.get("reference") or {}).get("window", {}).get("vs_random", {}).get("share"),
                                       (calibration.get("random") or {}).get("window", {}).get("vs_random", {}).get("share")))
    for label, m in d.get("metrics", {}).items():
        m["verdict"] = verdict(label, m, calibration)
    return d


def known_fidelity(agent_sha256: str | None, dataset, metric_label: str, policy: str | None = None,
                   q_estimator: str = "tabular", q_params: Mapping | None = None, top_k: int | None = None) -> dict | None:
    """The stored fidelity of one metric on ``dataset`` under the default test settings (the ones the
    bundled results ship with, or a run of the dashboard's page), or None when it was never measured.

    Returns ``{"verdict": sentence, "rows": table_records, "kind": verdict_kind, "origin": ...}``.
    """
    labels = [m.label for m in report_metrics()]
    if metric_label not in labels:
        labels.append(metric_label)
    config = FidelityConfig() if top_k is None else FidelityConfig(top_k=int(top_k))
    policy = policy or default_policy_choice(dataset)
    content = dataset.content_key()
    key = result_key(agent_sha256, content, labels, config.validate(), policy, q_estimator, q_params)
    payload = stored_result(key, agent_sha256, content)
    if payload is None or metric_label not in payload.get("metrics", {}):
        return None
    m = payload["metrics"][metric_label]
    calibration = payload.get("calibration")
    return {"verdict": m["verdict"], "rows": table_records({metric_label: m}), "kind": verdict_kind(m, calibration),
            "power": (calibration or {}).get("line"),
            "origin": "shipped with the bundled data" if is_shipped(key) else "computed before"}


def default_policy_choice(dataset) -> str:
    """The policy choice that ``None`` resolves to: ``episode`` where the dataset has checkpoints, else ``final``."""
    return "episode" if getattr(dataset, "has_checkpoints", False) else "final"


def is_shipped(key: str) -> bool:
    """Whether a verified result of ``key`` ships with the bundled assets (``assets/fidelity/``)."""
    return read_shipped(_shipped_path(key), NAMESPACE, key, _validator(key, None, None)) is not None


def result_payload(result: FidelityResult, key: str) -> dict:
    """What is stored: the summaries without the per-rollout records, and the key they answer."""
    d = result.to_dict()
    d["key"] = key
    d["dataset"] = {**d["dataset"], "path": None}  # a path on the machine that made it means nothing elsewhere
    return json.loads(json.dumps(d, default=_json_default))


def store_result(result: FidelityResult, key: str, folder: str | os.PathLike | None = None) -> Path | None:
    """Write the summary as a verified entry (:mod:`xrl_core.foundations.cache`) to the cache (or to ``folder``, e.g.
    assets/fidelity/); with the cache off and no ``folder``, nothing (None)."""
    if folder is None and not cache_enabled():
        return None
    payload = result_payload(result, key)
    check_payload(payload, key)  # never store what would not be served
    blob = json.dumps(payload, separators=(",", ":")).encode()
    target = Path(folder) if folder is not None else cache_dir() / NAMESPACE
    return atomic_write_text(target / f"{key}.json", entry_text(NAMESPACE, key, blob))


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
