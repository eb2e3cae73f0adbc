"""Plain-language sentences for people who do not work on reinforcement learning (guided demo, report)."""

from __future__ import annotations

from xrl_core.counterfactuals import equal_tolerance
from xrl_core.envs import EnvSpec, get_env_spec


def what_if_sentences(result, spec: EnvSpec, step: int) -> list[str]:
    """One plain sentence per branch from ``step``, for readers who do not know RL."""
    orig = float(result.original["return"])
    out = []
    for b in result.branches_at(step):
        diff = b.episode_return - orig
        if abs(diff) <= equal_tolerance(result.config, orig):
            change = "exactly the same score"
        else:
            points = f"{abs(diff):.0f}"
            change = (f"{points} point{'' if points == '1' else 's'} {'more' if diff > 0 else 'fewer'}"
                      " than what really happened")
        same = " (which fires the same engines as its own choice)" if getattr(b, "same_as_taken", False) else ""
        out.append(f"Had it chosen **{b.action_name}**{same} instead, the episode would have "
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
    from xrl_core.metrics import RADICALS

    story = RADICAL_STORIES.get(name)
    if story is not None:
        return story.format(label=label)
    term = RADICALS.get(name)
    formula = f" R(s,a) = {term.formula}" if term is not None and term.formula else ""
    return f"We weigh that by the {label} metric's term{formula} and take the step where the product is largest."


def headline_counts(summary: dict) -> str:
    """``"2 of 3 other choices would have ended worse, 0 the same and 1 better"``; with one alternative
    (CartPole's two actions), ``"the one other choice would have ended worse"``."""
    total = int(summary["total"])
    if total == 1:
        verdict = next(k for k in ("worse", "equal", "better") if summary[k])
        return "the one other choice would have ended " + {"equal": "the same"}.get(verdict, verdict)
    return (f"{summary['worse']} of {total} other choices would have ended worse, {summary['equal']} the same"
            f" and {summary['better']} better")


def env_story(env_id: str) -> str:
    spec = get_env_spec(env_id)
    return spec.story or spec.description


# How an episode ended, as what "it" did (and what it "would have" done): the outcome words of
# xrl_core.envs (OUTCOMES and the bundled envs' own) as verb phrases, so "it crashed", not "it ended crashed".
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
