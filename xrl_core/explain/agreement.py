"""Rank agreement across training: is an explanation stable, or an artifact of one moment of training?

The same episodes are scored under one metric (a :class:`~xrl_core.explain.metric_choice.MetricChoice`) with
each chosen training checkpoint as the agent, and with the final agent; every checkpoint is then
compared with the final agent, and each with the next one chosen (METHOD.md, *Across training*):

- **Spearman** rank correlation of the trajectory importance I_tau over the episodes, with a 95 %
  percentile-bootstrap interval over episodes (``draws`` resamples with replacement, seeded; the
  same resamples for every pair), widened to the figure where it lies outside (``widened``);
- **top-k in common**: the share of the k most important episodes that both rank in their top k,
  beside chance, ``k / n`` (two random k-subsets of n share k^2 / n episodes on average), and
  P(two random k-subsets share at least as many) (hypergeometric, exact);
- **critical steps**: per episode, whether the step of highest I(s_t, a_t) under one policy lies
  within +-``window`` steps of the other's; the share of episodes where it does, with a bootstrap
  interval, beside chance: two steps drawn uniformly from the same episode, averaged over episodes.

What a checkpoint changes. Checkpoints keep the acting weights only (xrl_core.agents.checkpoints): a
checkpoint's critic is the loaded agent's. A metric that reads neither the policy's probabilities
(``entropy``, ``kl``) nor a Q that the acting policy makes (``rollout``: there each checkpoint plays
on from every state, ``policy=final`` under it) scores every checkpoint alike by construction, so
:func:`agreement` refuses it in one line before any work. Every pair also says whether the two
policies' step importances are bit for bit the same (``same_scores``: a plugin metric may read the
policy through a way this module cannot see in advance).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.counterfactuals.job_cost import JobEstimate, q_estimate
from xrl_core.counterfactuals.policies import checkpoint_agent, resolve_policy_source
from xrl_core.explain.drift import parse_checkpoint_choice
from xrl_core.explain.metric_choice import MetricChoice
from xrl_core.foundations.errors import DatasetError, InvalidParameterError
from xrl_core.metrics import Scorer
from xrl_core.metrics.baselines import spearman
from xrl_core.metrics.importance import rank_order
from xrl_core.metrics.intervals import subset_dataset

DEFAULT_CHECKPOINTS = 4  # a handful, spread over training: the first, the last and evenly between
DEFAULT_TOP_K = 5
DEFAULT_WINDOW = 5
DEFAULT_DRAWS = 1000
MAX_DRAWS = 100_000
LEVEL = 0.95

# Q-estimators whose Q comes from the loaded agent's critic (V(o') of its branches or of the dataset's
# transitions), never from the acting weights a checkpoint holds.
CRITIC_ONLY_Q = ("tabular", "lookahead")
POLICY_INPUTS = ("probs_t",)  # the radical-term inputs (xrl_core.metrics.radical.INPUT_NAMES) the policy makes


# -- the statistics, on plain arrays ------------------------------------------------------------
@dataclass(frozen=True)
class Figure:
    """A figure and its 95 % interval (``None`` throughout where the figure is undefined)."""

    value: float | None
    low: float | None
    high: float | None
    widened: bool = False  # the bootstrap percentiles did not contain the figure; the interval was widened to it

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def bootstrap_indices(n: int, draws: int, seed: int) -> np.ndarray:
    """(draws, n) resamples of 0..n-1 with replacement, from ``seed`` alone (every pair uses the same ones)."""
    rng = np.random.default_rng([int(seed), 29])
    return rng.integers(0, max(int(n), 1), size=(int(draws), int(n))) if n else np.zeros((int(draws), 0), np.int64)


def _interval(value: float | None, values: Sequence[float]) -> Figure:
    """``value`` with the 2.5-97.5 % percentiles of its bootstrap ``values``, widened to contain it."""
    if value is None:
        return Figure(None, None, None)
    values = np.asarray([v for v in values if v is not None], np.float64)
    if values.size == 0:
        return Figure(float(value), float(value), float(value))
    alpha = (1.0 - LEVEL) / 2.0
    low, high = (float(x) for x in np.quantile(values, [alpha, 1.0 - alpha]))
    widened = not low <= value <= high
    return Figure(float(value), min(low, float(value)), max(high, float(value)), widened)


def _spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """:func:`xrl_core.metrics.baselines.spearman`, rounded to 12 digits: the same ranking is 1, not
    0.9999999999999998 (a correlation's float noise would put an interval's end beside its figure)."""
    rho = spearman(x, y)
    return None if rho is None else float(np.clip(round(rho, 12), -1.0, 1.0))


def spearman_figure(x, y, resamples: np.ndarray) -> Figure:
    """Spearman's rho of ``x`` and ``y`` (average ranks for ties) and its bootstrap interval over ``resamples``
    (rows of indices); undefined (``None``) where either side is constant. A resample on which a side is
    constant gives no value and is left out."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"spearman_figure needs two 1-d arrays of one length; got {x.shape} and {y.shape}")
    rho = _spearman(x, y)
    if rho is None:
        return Figure(None, None, None)
    return _interval(rho, [_spearman(x[idx], y[idx]) for idx in resamples])


def top_order(importance, episode_ids) -> np.ndarray:
    """Indices by importance, descending, ties to the lower episode id (the ranking's own rule)."""
    return rank_order(np.asarray(importance, np.float64), np.asarray(episode_ids, np.int64))


def chance_overlap_at_least(shared: int, k: int, n: int) -> float:
    """P(two k-subsets of n drawn at random share at least ``shared`` elements) (hypergeometric, exact)."""
    if n <= 0 or k <= 0:
        return 1.0
    k = min(int(k), int(n))
    total = math.comb(n, k)
    hits = sum(math.comb(k, j) * math.comb(n - k, k - j) for j in range(max(int(shared), 0), k + 1))
    return float(hits / total)


def top_k_shared(imp_a, imp_b, episode_ids, k: int) -> dict:
    """How many of the top ``k`` episodes two importances have in common, its share of k, and chance's."""
    n = len(episode_ids)
    k = min(int(k), n)
    if k < 1:
        return {"k": 0, "shared": 0, "share": None, "chance": None, "p_chance_at_least": None}
    a = set(np.asarray(episode_ids)[top_order(imp_a, episode_ids)[:k]].tolist())
    b = set(np.asarray(episode_ids)[top_order(imp_b, episode_ids)[:k]].tolist())
    shared = len(a & b)
    return {"k": k, "shared": shared, "share": shared / k, "chance": k / n,
            "p_chance_at_least": chance_overlap_at_least(shared, k, n)}


def window_chance(lengths, window: int) -> float | None:
    """Mean over episodes of P(|i - j| <= window) for two steps i, j drawn uniformly from the episode."""
    out = []
    for L in (int(x) for x in lengths):
        if L < 1:
            continue
        d = np.arange(1, min(int(window), L - 1) + 1)
        pairs = L + 2 * int(np.sum(L - d))
        out.append(pairs / (L * L))
    return float(np.mean(out)) if out else None


def critical_agreement(crit_a, crit_b, lengths, window: int, resamples: np.ndarray) -> dict:
    """Share of episodes whose critical steps lie within +-``window`` of each other, its bootstrap interval,
    and chance's (:func:`window_chance`). Episodes without steps (length 0) are left out."""
    crit_a, crit_b = np.asarray(crit_a, np.int64), np.asarray(crit_b, np.int64)
    lengths = np.asarray(lengths, np.int64)
    has = lengths > 0
    within = (np.abs(crit_a - crit_b) <= int(window)).astype(np.float64)
    within[~has] = np.nan
    if not has.any():
        return {"window": int(window), "episodes": 0, "within": 0, "share": Figure(None, None, None).to_dict(),
                "chance": None}
    share = float(np.nanmean(within))
    boot = [float(np.nanmean(within[idx])) for idx in resamples if has[idx].any()]
    return {"window": int(window), "episodes": int(has.sum()), "within": int(np.nansum(within)),
            "share": _interval(share, boot).to_dict(), "chance": window_chance(lengths[has], window)}


# -- one policy's scores, and two compared -------------------------------------------------------
@dataclass(eq=False)
class PolicyScores:
    """The episodes' I_tau, critical steps and step importances under one policy (dataset order)."""

    label: str  # "checkpoint 12" or "final agent"
    checkpoint_id: int | None
    training_step: int | None
    importance: np.ndarray = field(repr=False)  # (n,) I_tau
    critical: np.ndarray = field(repr=False)  # (n,) the step of highest I(s_t, a_t); -1 for an empty episode
    steps: np.ndarray = field(repr=False)  # every episode's I(s_t, a_t), concatenated

    @classmethod
    def of(cls, scores, label: str, checkpoint_id=None, training_step=None) -> "PolicyScores":
        crit = np.array([int(s.critical_steps(1)[0]) if len(s.importance) else -1 for s in scores.scores], np.int64)
        steps = (np.concatenate([np.asarray(s.importance, np.float64) for s in scores.scores])
                 if len(scores.scores) else np.zeros(0))
        return cls(label, checkpoint_id, training_step, scores.importance, crit, steps)


def compare(a: PolicyScores, b: PolicyScores, episode_ids, lengths, k: int, window: int,
            resamples: np.ndarray) -> dict:
    """Every agreement figure of ``a`` against ``b`` over the same episodes."""
    rho = spearman_figure(a.importance, b.importance, resamples)
    return {"a": a.label, "a_checkpoint": a.checkpoint_id, "a_training_step": a.training_step,
            "b": b.label, "b_checkpoint": b.checkpoint_id, "b_training_step": b.training_step,
            "spearman": rho.to_dict(), "top_k": top_k_shared(a.importance, b.importance, episode_ids, k),
            "critical_steps": critical_agreement(a.critical, b.critical, lengths, window, resamples),
            "same_scores": bool(a.steps.shape == b.steps.shape and np.array_equal(a.steps, b.steps))}


# -- what can be compared ------------------------------------------------------------------------
def reads_acting_policy(choice) -> bool:
    """Whether scoring under ``choice`` reads anything a checkpoint changes (its acting weights)."""
    if any(name in POLICY_INPUTS for name in choice.metric.term.inputs):
        return True
    return choice.q_estimator not in CRITIC_ONLY_Q


def check_choice(choice) -> None:
    """Refuse, in one line, a choice under which every checkpoint would score alike by construction."""
    if not reads_acting_policy(choice):
        raise InvalidParameterError(
            f"{choice.label} with the {choice.q_estimator} Q-estimator reads only the critic, and checkpoints keep the"
            " acting weights alone, so every checkpoint would rank the episodes exactly alike: choose a metric that"
            " reads the policy (entropy, kl) or the rollout Q-estimator (each checkpoint plays on)")
    if choice.q_estimator == "rollout" and choice.q_params_dict.get("policy") == "episode":
        raise InvalidParameterError(
            "the rollout Q-estimator with policy=episode lets each episode's own checkpoint play on, whichever"
            " checkpoint is asked, so they would agree by construction: drop policy=episode (under each checkpoint,"
            " that checkpoint plays on)")


def _q_params(choice) -> dict:
    params = choice.q_params_dict
    if choice.q_estimator == "rollout":
        params["policy"] = "final"  # the agent asked (a checkpoint, or the final agent) plays on
    return params


def spread_checkpoints(ids: Sequence[int], n: int = DEFAULT_CHECKPOINTS) -> list[int]:
    """``n`` checkpoint ids spread evenly over ``ids`` (sorted), the first and the last among them."""
    ids = sorted(int(i) for i in ids)
    if not ids:
        return []
    n = max(1, min(int(n), len(ids)))
    if n == 1:
        return [ids[-1]]
    return sorted({ids[round(j * (len(ids) - 1) / (n - 1))] for j in range(n)})


def choose_checkpoints(text: "str | Sequence[int] | None", ids: Sequence[int]) -> list[int]:
    """``None``: :func:`spread_checkpoints`; else ``all``, ``first,last`` or ids, as ``xrl drift`` reads them."""
    if text is None:
        if not ids:
            parse_checkpoint_choice(None, ids)  # its one line: no checkpoint in the file
        return spread_checkpoints(ids)
    if not isinstance(text, str):
        text = ",".join(str(int(i)) for i in text)
    return parse_checkpoint_choice(text, ids)


def subsample(dataset, episodes: int | None, seed: int):
    """``episodes`` of the dataset's episodes drawn without replacement from ``seed``, in dataset order
    (all of them where ``episodes`` is None or not smaller)."""
    n = len(dataset)
    if episodes is None or episodes >= n:
        return dataset
    if episodes < 2:
        raise InvalidParameterError(f"--episodes must be at least 2 (a rank correlation needs two); got {episodes}")
    rng = np.random.default_rng([int(seed), 2929])
    return subset_dataset(dataset, np.sort(rng.choice(n, int(episodes), replace=False)))


# -- the whole job -------------------------------------------------------------------------------
def agreement_estimate(agent, dataset, choice, asked: int, episodes: int | None = None, seed: int = 0):
    """What scoring under ``asked`` policies will cost (a :class:`xrl_core.counterfactuals.job_cost.JobEstimate`, or None where
    the Q-estimator makes Q in one batched pass): the rollout Q is played by each policy in turn; the lookahead
    branches depend on the env alone, so they are played once."""
    one = q_estimate(choice.q_estimator, _q_params(choice), agent, subsample(dataset, episodes, seed))
    if one is None:
        return None
    times = int(asked) if choice.q_estimator == "rollout" else 1
    what = one.what if times == 1 else f"{one.what}, once under each of the {times} policies"
    return JobEstimate(what, one.seconds * times, one.basis,
                       "fewer episodes (--episodes N) or checkpoints (--checkpoints first,last)")



@dataclass
class AgreementResult:
    env_id: str
    choice: dict  # MetricChoice.to_dict()
    label: str
    episodes: int
    dataset_episodes: int
    episode_ids: list[int] = field(repr=False)
    k: int
    window: int
    draws: int
    seed: int
    policies: list[dict]  # label, checkpoint_id, training_step, in order (the final agent last)
    vs_final: list[dict]  # each checkpoint against the final agent
    consecutive: list[dict]  # each chosen checkpoint against the next one chosen
    sentence: str
    elapsed_s: float = 0.0

    def to_dict(self) -> dict:
        return {"env_id": self.env_id, "metric": self.choice, "label": self.label, "episodes": self.episodes,
                "dataset_episodes": self.dataset_episodes, "episode_ids": self.episode_ids, "k": self.k,
                "window": self.window, "draws": self.draws, "seed": self.seed, "level": LEVEL,
                "interval": "percentile bootstrap over episodes (the same resamples for every pair), widened to the"
                            " figure where it lies outside",
                "policies": self.policies, "vs_final": self.vs_final, "consecutive": self.consecutive,
                "sentence": self.sentence, "elapsed_s": self.elapsed_s}


def agreement(agent, dataset, choice, checkpoints: "str | Sequence[int] | None" = None, k: int = DEFAULT_TOP_K,
              window: int = DEFAULT_WINDOW, episodes: int | None = None, draws: int = DEFAULT_DRAWS, seed: int = 0,
              checkpoints_file=None, progress=None, executor=None) -> AgreementResult:
    """Score ``dataset`` (or ``episodes`` of it) under ``choice`` with each chosen checkpoint and the final
    ``agent``, and compare the rankings and critical steps (module doc). ``progress(done, total)`` counts
    episodes scored, over every policy."""
    started = time.perf_counter()
    check_choice(choice)
    if k < 1 or window < 0 or not 0 <= draws <= MAX_DRAWS:
        raise InvalidParameterError(f"k must be at least 1, the window 0 or more and draws 0..{MAX_DRAWS};"
                                    f" got k={k}, window={window}, draws={draws}")
    if not dataset.has_checkpoints and checkpoints_file is None:
        raise DatasetError("this dataset names no training checkpoints, so there is no training to compare across:"
                           " record the data with `xrl train` (it saves the weights that played each episode)")
    store = resolve_policy_source(agent, dataset, "episode", checkpoints_file).store
    ids = choose_checkpoints(checkpoints, store.ids)
    data = subsample(dataset, episodes, seed)
    if not len(data):
        raise DatasetError("the dataset holds no episodes; collect some first")
    choice = MetricChoice.make(choice.metric, None, choice.q_estimator, _q_params(choice), choice.aggregate)
    asked = [(f"checkpoint {i}", i, int(store.timestep(i)), checkpoint_agent(agent, store, i)) for i in ids]
    asked.append(("final agent", None, None, agent))
    n = len(data)
    scored: list[PolicyScores] = []
    for j, (label, cid, step, who) in enumerate(asked):
        report = None if progress is None else (lambda d, _t, j=j: progress(j * n + d, n * len(asked)))
        scorer = Scorer(who, data, choice.q_estimator, choice.q_params_dict, executor=executor)
        scores = scorer.score_dataset(choice.metric, aggregate=choice.aggregate, progress=report)
        scored.append(PolicyScores.of(scores, label, cid, step))
    episode_ids = np.array([t.episode_id for t in data.trajectories], np.int64)
    lengths = data.lengths()
    resamples = bootstrap_indices(n, draws, seed)
    final = scored[-1]
    vs_final = [compare(p, final, episode_ids, lengths, k, window, resamples) for p in scored[:-1]]
    consecutive = [compare(a, b, episode_ids, lengths, k, window, resamples)
                   for a, b in zip(scored[:-2], scored[1:-1])]
    return AgreementResult(
        env_id=data.env_id, choice=choice.to_dict(), label=choice.label, episodes=n, dataset_episodes=len(dataset),
        episode_ids=episode_ids.tolist(), k=min(int(k), n), window=int(window), draws=int(draws), seed=int(seed),
        policies=[{"policy": p.label, "checkpoint_id": p.checkpoint_id, "training_step": p.training_step}
                  for p in scored],
        vs_final=vs_final, consecutive=consecutive, sentence=agreement_sentence(vs_final, min(int(k), n), window),
        elapsed_s=round(time.perf_counter() - started, 3))


def _rho(row: dict) -> str:
    s = row["spearman"]
    return "undefined" if s["value"] is None else f"{s['value']:.2f} (95% {s['low']:.2f} to {s['high']:.2f})"


def agreement_sentence(vs_final: Sequence[dict], k: int, window: int) -> str:
    """The earliest and the latest checkpoint asked, against the final agent, in words."""
    if not vs_final:
        return "No checkpoint was asked."

    def one(row: dict) -> str:
        top, crit = row["top_k"], row["critical_steps"]
        share = crit["share"]["value"]
        crit_text = ("no critical step to compare" if share is None else
                     f"critical steps within ±{window} in {share:.0%} of episodes"
                     f" (chance {crit['chance']:.0%})")
        return (f"{row['a']} (training step {row['a_training_step']:,}): Spearman {_rho(row)}, {top['shared']} of"
                f" the top {k} in common (chance {top['chance'] * k:.2f}), {crit_text}")

    first, last = vs_final[0], vs_final[-1]
    text = "Against the final agent, " + one(first)
    if last is not first:
        text += "; " + one(last)
    same = [r["a"] for r in vs_final if r["same_scores"]]
    if same:
        text += (f". {', '.join(same)} scored every step exactly as the final agent: this metric reads nothing"
                 " those checkpoints change")
    return text + "."
