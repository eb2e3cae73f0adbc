"""Plain-language sentences for people who do not work on reinforcement learning (guided demo, report)."""

from __future__ import annotations

from xrl_core.counterfactuals.records import null_record
from xrl_core.envs.spec import EnvSpec, get_env_spec
from xrl_core.metrics import RADICALS


def _points(diff: float) -> str:
    points = f"{abs(diff):.0f}"
    return f"{points} point{'' if points == '1' else 's'}"


def null_sentence(result, step: int) -> str | None:
    """What the agent's own choice at ``step``, played on the same way (the null branch), scored, beside the
    recorded episode's score: the yardstick of the what-if sentences."""
    n = null_record(result, step)
    if n is None:
        return None
    orig = float(result.original["return"])
    if n["samples"] > 1:
        ended_as = ", ".join(f"{ended(o, would=True)} in {c} of {n['samples']}" for o, c in n["outcomes"].items())
        spread = (f" (95% interval of the mean {n['low']:.0f} to {n['high']:.0f})" if n["low"] is not None else "")
        return (f"Its own choice, **{n['action_name']}**, played on {n['samples']} times by the same (sampled) policy,"
                f" scored **{n['return']:.0f}** on average{spread}; it would have {ended_as}. The recorded episode"
                f" scored {orig:.0f}: the comparisons below are with its own choice played on, not with the record.")
    return (f"Its own choice, **{n['action_name']}**, played on by the same policy, would have"
            f" **{ended(n['outcome'], would=True)}** ({n['length']:.0f} steps, a score of **{n['return']:.0f}**;"
            f" the recorded episode scored {orig:.0f}): the comparisons below are with this, one rollout each.")


def what_if_sentences(result, spec: EnvSpec, step: int) -> list[str]:
    """Plain sentences for readers who do not know RL: the null branch at ``step`` (:func:`null_sentence`),
    then one per alternative tried there, compared with it (its interval where sampled)."""
    out = [s] if (s := null_sentence(result, step)) else []
    branches = result.branches_at(step)
    for c in result.comparisons_at(step):
        bs = [b for b in branches if b.action_index == c["action_index"]]
        same = " (which fires the same engines as its own choice)" if c.get("same_as_taken") else ""
        diff = float(c["return_change"])
        more = "more" if diff > 0 else "fewer"
        if c["rule"] == "interval":
            low, high = (c["low"], c["high"]) if diff > 0 else (-c["high"], -c["low"])
            interval = f"95% interval of the difference {low:.0f} to {high:.0f} {more}"
            if c["compared"] == "equal":
                change = (f"no clear difference from its own choice played on ({c['null_return']:.0f} on average;"
                          f" 95% interval of the difference {c['low']:+.0f} to {c['high']:+.0f})")
            else:
                change = f"{_points(diff)} {more} on average than its own choice played on ({interval})"
            outcomes: dict[str, int] = {}
            for b in bs:
                outcomes[b.outcome] = outcomes.get(b.outcome, 0) + 1
            ended_as = ", ".join(f"{ended(o, would=True)} in {k} of {len(bs)}" for o, k in outcomes.items())
            out.append(f"Had it chosen **{c['action_name']}**{same} instead, over {len(bs)} continuations it would have"
                       f" scored **{c['mean_return']:.0f}** on average (it would have {ended_as}): {change}.")
            continue
        if c["compared"] == "equal":
            change = f"about the same score as its own choice played on ({c['null_return']:.0f})"
        else:
            change = f"{_points(diff)} {more} than its own choice played on ({c['null_return']:.0f}; one rollout each)"
        b = bs[0]
        out.append(f"Had it chosen **{c['action_name']}**{same} instead, the episode would have "
                   f"**{ended(b.outcome, would=True)}** ({b.length} steps, a score of {b.episode_return:.0f}): {change}.")
    return out


# What each built-in radical term R(s,a) weighs the decision gap by, in plain words: the guided demo's
# "how we measure critical" must describe the chosen metric, not always v_goal's.
RADICAL_STORIES = {
    "classic": "We take the step where that gap is largest, with no other weighting (the {label} metric).",
    "naive": ("We weigh that by how far the chosen action stood out from the average of its options (the {label}"
              " metric) and take the step where the product is largest."),
    "bellman": ("We weigh that by how much the agent's estimate was off, by how much the next step surprised it"
                " (the {label} metric), and take the step where the product is largest."),
    "entropy": ("We weigh that by how sure the agent was of its choice (the {label} metric) and take the step"
                " where the product is largest."),
    "v_norm": ("We weigh that by how well things looked at that moment compared with the rest of the data (the"
               " {label} metric) and take the step where the product is largest."),
    "v_goal": ("We weigh that by how close the agent felt to its final outcome (the {label} metric) and take the"
               " step where the product is largest."),
    "kl": ("We weigh that by how far the agent's choices there differed from a reference spread (the {label}"
           " metric) and take the step where the product is largest."),
}


def radical_story(name: str, label: str) -> str:
    """How the metric ``name`` (shown as ``label``) weighs a step's decision gap, in plain words."""
    story = RADICAL_STORIES.get(name)
    if story is not None:
        return story.format(label=label)
    term = RADICALS.get(name)
    formula = f" R(s,a) = {term.formula}" if term is not None and term.formula else ""
    return f"We weigh that by the {label} metric's term{formula} and take the step where the product is largest."


def headline_counts(summary: dict) -> str:
    """``"2 of 3 other choices would have ended worse than its own choice played on, 0 the same and 1 better
    (one rollout each)"``; sampled, ``"... 1 better and 1 showed no clear difference (8 continuations each)"``;
    with one alternative (CartPole's two actions), ``"the one other choice would have ended worse than ..."``."""
    total = int(summary["total"])
    sampled = summary.get("rule") == "interval"
    than = " than its own choice played on"
    how = f" ({summary['samples']} continuations each)" if sampled else " (one rollout each)"
    if total == 1:
        verdict = next(k for k in ("worse", "equal", "better") if summary[k])
        if verdict == "equal":
            return ("the one other choice showed no clear difference from its own choice played on" if sampled else
                    "the one other choice would have ended the same as its own choice played on") + how
        return f"the one other choice would have ended {verdict}{than}" + how
    if sampled:
        return (f"{summary['worse']} of {total} other choices would have ended worse{than}, {summary['better']} better"
                f" and {summary['equal']} showed no clear difference" + how)
    return (f"{summary['worse']} of {total} other choices would have ended worse{than}, {summary['equal']} the same"
            f" and {summary['better']} better" + how)


def env_story(env_id: str) -> str:
    spec = get_env_spec(env_id)
    return spec.story or spec.description


# How an episode ended, as what "it" did (and what it "would have" done): the outcome words of
# xrl_core.envs.spec (OUTCOMES and the bundled envs' own) as verb phrases, so "it crashed", not "it ended crashed".
_ENDED = {"landed": ("landed", "landed"), "crashed": ("crashed", "crashed"), "fell": ("fell", "fallen"),
          "goal reached": ("reached the goal", "reached the goal"),
          "reached the end": ("reached the end", "reached the end"),
          "time limit": ("ran into the time limit", "run into the time limit"),
          "balanced": ("stayed balanced until the time limit", "stayed balanced until the time limit"),
          "terminated": ("was ended by the env", "been ended by the env"),
          "running": ("was cut off before its end", "been cut off before its end")}


def ended(outcome: str, would: bool = False) -> str:
    """``it {ended(outcome)}``, or ``it would have {ended(outcome, would=True)}``, for any outcome word
    (an unknown one is quoted)."""
    past, participle = _ENDED.get(str(outcome), (f"ended with the outcome '{outcome}'",
                                                 f"ended with the outcome '{outcome}'"))
    return participle if would else past


def pick_sentence(row: dict, n_episodes: int, top_k: int, spec: EnvSpec) -> str:
    return (f"The agent's {n_episodes} recorded episodes were each scored by how decisive their moments were. "
            f"Of the {min(top_k, n_episodes)} most decisive ones, episode {row['episode_id']} went best: it "
            f"**{ended(row['outcome'])}** ({row['length']} steps, a score of {row['return']:.0f}, "
            + ("a success)." if row["success"] else "not a success)."))


PICK_RULE = ("We show the episode the paper's rule picks: among the {k} episodes whose moments mattered most"
             " under {metric} (highest mean importance), the one with the best outcome.")


def pick_story(row: dict, report: dict, n_episodes: int, top_k: int, metric: str, spec: EnvSpec) -> list[str]:
    """The guided demo's account of the pick, failure first: the rule, what the pick did, and how
    the top k compare with chance and with the best possible (``report``: :func:`top_k_report`)."""
    k = min(int(top_k), n_episodes)
    top = report["top_k"]
    base = report["baselines"]
    chance, oracle = base["chance"]["success_count"], base["oracle"]["success_count"]
    got = int(round(top["success_count"]))
    how = (f"episode {row['episode_id']} **{ended(row['outcome'])}** ({row['length']} steps, a score of"
           f" {row['return']:.0f})")
    rule = PICK_RULE.format(k=k, metric=metric)
    if not row["success"]:
        return [f"**First, what went wrong:** even the best of the {k} episodes {metric} rates most decisive did not"
                f" succeed: {how}. None of those {k} succeeded, where {k} episodes drawn at random would hold"
                f" {chance:.1f} successes on average and the best {k} hold {oracle:.0f}. On this data {metric} points"
                " at decisive *failures*, not at good behaviour; below we look at what the agent could have done"
                " instead at its most decisive moment. " + rule]
    compare = ("more than" if got > chance + 0.5 else "about as many as" if abs(got - chance) <= 0.5 else "fewer than")
    return [f"Of the agent's {n_episodes} recorded episodes, {how} (a success). {got} of the {k} episodes {metric}"
            f" rates most decisive succeeded: {compare} {k} random episodes would ({chance:.1f} on average; the best"
            f" {k} hold {oracle:.0f}). " + rule]


def _clearest(comparisons: list[dict]) -> dict | None:
    """The alternative whose difference from the null branch is largest among those with a verdict."""
    decided = [c for c in comparisons if c["compared"] != "equal"]
    return max(decided, key=lambda c: abs(float(c["return_change"]))) if decided else None


def forcing_phrase(c: dict) -> str:
    """``forcing **X** instead ended 40 points lower than its own choice, on average over 8 continuations (95%
    25 to 55)``: against the agent's own choice played on (the null branch); one rollout each where not sampled."""
    diff = float(c["return_change"])
    way = "higher" if diff > 0 else "lower"
    if c["rule"] == "interval":
        low, high = (c["low"], c["high"]) if diff > 0 else (-c["high"], -c["low"])
        return (f"forcing **{c['action_name']}** instead ended {_points(diff)} {way} than its own choice, on average"
                f" over {c['samples']} continuations (95% {low:.0f} to {high:.0f})")
    return f"forcing **{c['action_name']}** instead ended {_points(diff)} {way} than its own choice (one rollout each)"


def decisive_headline(result, spec: EnvSpec, step: int) -> str:
    """The guided demo's first sentence: how the episode ended, then what the other choices at ``step`` did
    against the agent's own choice played on by the same policy (the null branch), true to the rule used:
    the 95% interval of the mean difference where sampled ("no clear difference" otherwise), one rollout
    each where not. Never "worse" for a difference the rule does not count."""
    orig = result.original
    what = (f"The agent **{ended(orig['outcome'])}** (a score of {float(orig['return']):.0f} in {orig['length']}"
            f" steps).")
    comparisons = result.comparisons_at(step)
    total = len(comparisons)
    if not total:
        return what
    sampled = any(c["rule"] == "interval" for c in comparisons)
    worse = sum(c["compared"] == "worse" for c in comparisons)
    better = sum(c["compared"] == "better" for c in comparisons)
    same = total - worse - better
    clearest = _clearest(comparisons)
    others = "the one other choice" if total == 1 else f"the {total} other choices"
    if clearest is None:
        if sampled:
            tail = (f"none of {others} made a clear difference against its own choice played on (the 95% interval of"
                    f" each mean difference over {comparisons[0]['samples']} continuations includes 0)")
        else:
            tail = f"{others} ended about the same as its own choice played on (one rollout each)"
        return f"{what} At its most decisive moment, step {step}, {tail}."
    lower_word = "clearly lower" if sampled else "lower"
    higher_word = "clearly higher" if sampled else "higher"
    same_word = "no clear difference" if sampled else "about the same"
    counts = [f"{n} {w}" for n, w in ((worse, lower_word), (better, higher_word), (same, same_word)) if n]
    if total == 1:
        return f"{what} At its most decisive moment, step {step}, {forcing_phrase(clearest)}."
    return (f"{what} At its most decisive moment, step {step}, {forcing_phrase(clearest)}; of {others}, "
            + ", ".join(counts) + ".")
