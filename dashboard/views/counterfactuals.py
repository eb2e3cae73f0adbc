"""Counterfactuals: force another action at a critical state (or any step), let the agent play on."""

from __future__ import annotations

import streamlit as st

from dashboard import agent_versus, cf_view, context, glossary, messages, pages, selection
from dashboard.timeline import clickable_timeline
from xrl_core.explain import ui_records
from xrl_core.counterfactuals.records import DEFAULT_SAMPLES, CounterfactualConfig

CRITICAL_SHOWN = 10
CONTINUATIONS = {"auto": "as the episode was played ({played})", "mode": "its mode (one rollout each)",
                 "sampled": "sampled"}

st.title("Counterfactuals")
st.caption("From a state of the trajectory, every other action is forced once; then the agent plays on to the end "
           "of the episode. So is its own action (the null branch): the alternatives are compared with it, the"
           " recorded episode stays what happened. Each branch starts from the exact recorded state (replayed from the"
           " episode's seed).")

# The paper's pick from its stored Q, V and pi (context.EpisodeContext): the agent loads when a branch is played,
# another episode is chosen, or in the background once the page is drawn.
ctx = context.load_episode_context()
episode = context.episode_picker(ctx, key="cf_episode")
traj = ctx.trajectory(episode)
steps = ctx.score_of(episode)
critical = ui_records.critical_steps(steps, min(CRITICAL_SHOWN, traj.length))
step_rows = ui_records.step_records(traj, steps, ctx.spec, critical)

# The shared step (chosen here, on One trajectory, by a chart click or in a link) sets the widgets;
# "a critical state" when it is one, "any step" otherwise.
wanted = selection.chosen_step(traj.length - 1)
shown = st.session_state.get("cf_critical") if st.session_state.get("cf_mode", "a critical state") == \
    "a critical state" else st.session_state.get("cf_step")
if wanted is not None and wanted != shown:
    st.session_state["cf_mode"] = "a critical state" if wanted in critical else "any step"
    st.session_state["cf_critical" if wanted in critical else "cf_step"] = wanted
# Widget values left over from another episode may not fit this one.
if st.session_state.get("cf_critical") not in critical:
    st.session_state.pop("cf_critical", None)
if not 0 <= st.session_state.get("cf_step", 0) < traj.length:
    st.session_state.pop("cf_step", None)
if "cf_step" not in st.session_state:
    st.session_state["cf_step"] = critical[0] if critical else 0

clicked = clickable_timeline(step_rows, critical, wanted if wanted is not None else (critical[0] if critical else None),
                             key=f"cf_chart_{episode}")
if clicked is not None:
    selection.set_chosen_step(min(clicked, traj.length - 1))
    st.rerun()  # the widgets below follow the clicked step

left, right = st.columns([3, 2])
with left:
    mode = st.radio("Branch from", ["a critical state", "any step"], horizontal=True, key="cf_mode",
                    on_change=lambda: selection.set_chosen_step(
                        st.session_state.get("cf_critical") if st.session_state["cf_mode"] == "a critical state"
                        else st.session_state.get("cf_step")),
                    help="Critical states are the steps with the highest I(s,a) under the chosen metric. " + glossary.I)
    if mode == "a critical state":
        step = st.selectbox(
            "Critical state", critical, key="cf_critical",
            on_change=lambda: selection.set_chosen_step(st.session_state["cf_critical"]), help=glossary.I,
            format_func=lambda t: f"#{critical.index(t) + 1} · step {t} · I = {ui_records.fmt_score(steps.importance[t])} · "
                                  f"the agent chose '{step_rows[t]['action']}'",
        )
    else:
        step = st.slider("Step", 0, traj.length - 1, key="cf_step",
                         on_change=lambda: selection.set_chosen_step(st.session_state["cf_step"]))
    scope = st.radio("Which steps to branch", ["all alternatives at this step", "top-M critical steps"],
                     horizontal=True, key="cf_scope",
                     help="One step gives a handful of branches (fast); top-M branches at each of the M most "
                          "important steps.")
    top_m = None
    if scope == "top-M critical steps":
        top_m = int(st.number_input("M (critical steps)", min_value=1, max_value=50, value=3, step=1, key="cf_top_m"))
with right:
    with st.expander("Options"):
        hold = int(st.number_input("Hold the forced action for n steps", min_value=1, max_value=100, value=1,
                                   step=1, key="cf_hold"))
        played = "sampled" if traj.policy == "stochastic" else "its mode"
        after = st.radio("Policy after the branch", list(CONTINUATIONS), key="cf_continuation",
                         format_func=lambda k: CONTINUATIONS[k].format(played=played), help=(
                             "Who plays on after the forced action, for the alternatives and the null branch alike."
                             " By default as the episode was played: an episode recorded with sampled actions (the"
                             " training rollouts) is played on by the sampled policy, several times, and the verdicts"
                             " use intervals; others by the policy's mode, one rollout each."))
        stochastic = {"auto": traj.policy == "stochastic", "mode": False, "sampled": True}[after]
        samples = int(st.number_input("Continuations per alternative (sampled)", min_value=2, max_value=50,
                                      value=DEFAULT_SAMPLES, step=1, key="cf_samples", disabled=not stochastic,
                                      help="Each alternative and the null branch are played on this many times; an"
                                           " alternative is worse or better only where the 95% interval of its mean"
                                           " return difference from the null branch excludes 0."))
        seed = int(st.number_input("Seed for sampling", min_value=0, value=0, step=1, key="cf_seed",
                                   disabled=not stochastic))
        equal_tol = float(st.number_input(
            "One rollout each: count returns this close to the null branch's as equal", min_value=0.0, value=1e-6,
            step=1.0, format="%g", key="cf_equal_tol", disabled=stochastic,
            help="Returns within this many points of the null branch's (the agent's own action, played on) count"
                 " as equal."))
        equal_rtol = float(st.number_input(
            "… or within this share of the null branch's return", min_value=0.0, max_value=0.99, value=0.01,
            step=0.01, format="%g", key="cf_equal_rtol", disabled=stochastic,
            help="Near-ties are ties: by default a branch within 1% of the null branch's return (296 against 295)"
                 " did as well, not better. 0 compares exactly. Sampled continuations use the interval instead."))
    n_alt = ctx.spec.n_actions - 1
    n_steps = top_m or 1
    st.metric("Branches to play", (n_alt + 1) * min(n_steps, traj.length) * (samples if stochastic else 1),
              help="Every alternative and the null branch (the agent's own action, played on) at each branch step,"
                   " times the continuations when sampled.")

config = CounterfactualConfig(
    branch_steps=f"top:{top_m}" if top_m else (int(step),),
    hold=hold, stochastic=stochastic, samples=samples if stochastic else 1, seed=seed, equal_tol=equal_tol,
    equal_rtol=equal_rtol,
)
focus = int(step) if not top_m else int(critical[0])
policy = cf_view.policy_choice(ctx)
key = cf_view.run_key(ctx, episode, config, policy)
clicked = st.button("Generate counterfactuals", type="primary", key="cf_generate", icon=":material/call_split:")
entry = cf_view.stored(key)
if clicked:
    with messages.user_errors():
        config.validate()
    entry = cf_view.generate(ctx, traj, config, focus, policy)
if entry is None:
    st.info("Choose a state and press **Generate counterfactuals**. With the default options at one step this "
            f"plays {n_alt} alternative paths and the agent's own action"
            + (f", {samples} times each," if stochastic else "") + " and renders them side by side.")
else:
    cf_view.show_result(ctx, traj, entry, "cf")
    st.page_link(pages.PAGES["downloads"], label="Download the results (CSV, JSON) and the video (MP4)",
                 icon=":material/download:")
agent_versus.show(ctx, traj, focus, samples if stochastic else 1, seed)

if getattr(ctx, "is_light", False):  # drawn without the agent: load it now for the branches
    context.warm_up(ctx.selection)
