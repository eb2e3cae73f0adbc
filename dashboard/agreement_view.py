"""The "Across training" page's agreement figures (xrl_core.explain.agreement): does the sidebar's metric rank the same
episodes, and point at the same steps, under earlier checkpoints? Computed on demand, kept for the session."""

from __future__ import annotations

import streamlit as st

from dashboard import messages
from xrl_core.explain.agreement import DEFAULT_TOP_K, DEFAULT_WINDOW, agreement, agreement_estimate, check_choice
from xrl_core.foundations.errors import InvalidParameterError

BRANCHING_EPISODES = 10  # default sample where the Q-estimator branches (each checkpoint plays its own)


def _rows(rows: list[dict], against: bool) -> list[dict]:
    out = []
    for r in rows:
        rho, crit, top = r["spearman"], r["critical_steps"]["share"], r["top_k"]
        row = {"checkpoint": r["a"], "training step": r["a_training_step"]}
        if not against:
            row["next"] = r["b"]
        row.update({"Spearman": rho["value"], "Spearman 95% low": rho["low"], "Spearman 95% high": rho["high"],
                    f"top-{top['k']} shared": f"{top['shared']} of {top['k']}",
                    "critical steps agree": crit["value"], "critical 95% low": crit["low"],
                    "critical 95% high": crit["high"]})
        out.append(row)
    return out


def _table(rows: list[dict]) -> None:
    share = st.column_config.NumberColumn(format="percent")
    rho = st.column_config.NumberColumn(format="%.2f")
    st.dataframe(rows, hide_index=True, width="stretch",
                 column_config={"checkpoint": st.column_config.TextColumn(pinned=True), "Spearman": rho,
                                "Spearman 95% low": rho, "Spearman 95% high": rho, "critical steps agree": share,
                                "critical 95% low": share, "critical 95% high": share})


def show(ctx, checkpoint_ids: list[int]) -> None:
    """The agreement of ``checkpoint_ids`` with the final agent (and with each other) under ``ctx.choice``."""
    st.subheader("Does the explanation hold across training?")
    st.markdown(f"The episodes scored under **{ctx.choice.label}** with each checkpoint as the agent, against the"
                " final agent and the next checkpoint: the rank correlation of their importance (Spearman, 95%"
                f" bootstrap interval over episodes), how many of the top {DEFAULT_TOP_K} they share, and how often"
                f" an episode's most critical step lies within ±{DEFAULT_WINDOW} steps.")
    try:
        check_choice(ctx.choice)
    except InvalidParameterError as exc:
        st.info(f"{exc} in the sidebar.")
        return
    if not checkpoint_ids:
        st.caption("Choose checkpoints above to compare them.")
        return
    n = len(ctx.dataset)
    branching = not ctx.scorer.estimator.obs_only
    episodes = int(st.number_input(
        "Episodes to score (a seeded sample)", 2, max(n, 2), min(n, BRANCHING_EPISODES if branching else n),
        key="training_agreement_episodes",
        help="Every chosen checkpoint and the final agent score these episodes; fewer is faster."))
    ids = sorted(int(i) for i in checkpoint_ids)
    key = ("agreement", ctx.agent_key, ctx.dataset_key, ctx.choice_json, tuple(ids), episodes)
    kept = st.session_state.setdefault("training_agreement", {})
    result = kept.get(key)
    if result is None:
        with messages.user_errors(where=st):
            estimate = agreement_estimate(ctx.agent, ctx.dataset, ctx.choice, len(ids) + 1, episodes)
        if estimate is not None:
            st.caption(f"Estimated time: {estimate.text}.")
    if st.button("Compare the rankings across these checkpoints", key="training_agreement_run") and result is None:
        with st.status("Scoring the episodes under every checkpoint…", expanded=True) as status:
            bar = st.progress(0.0, text="Episodes scored: 0")

            def on_episode(done: int, total: int) -> None:
                if done == total or done % 50 == 0:
                    bar.progress(min(1.0, done / max(total, 1)), text=f"Episodes scored: {done} / {total}")

            with messages.user_errors(where=st):
                result = agreement(ctx.agent, ctx.dataset, ctx.choice, ids, episodes=episodes, progress=on_episode)
            status.update(label=f"Compared {len(ids)} checkpoints with the final agent in {result.elapsed_s:.1f} s",
                          state="complete", expanded=False)
        kept.clear()  # one result per session is enough; the scores behind it stay in the disk cache
        kept[key] = result
    if result is None:
        return
    d = result.to_dict()
    st.success(d["sentence"])
    _table(_rows(d["vs_final"], against=True))
    first = d["vs_final"][0]
    crit_chance = first["critical_steps"]["chance"]
    st.caption(f"Against the final agent, over {d['episodes']:,} episodes. Chance: {first['top_k']['chance'] * d['k']:.2f}"
               f" of the top {d['k']} shared on average (k/n); critical steps within ±{d['window']} in"
               f" {'n/a' if crit_chance is None else f'{crit_chance:.0%}'} of episodes (two steps drawn at random)."
               f" Intervals: {d['draws']} bootstrap resamples of the episodes, seed {d['seed']}. Checkpoints keep"
               " no critic: under a tabular or lookahead Q the ΔQ factor is the final agent's for all of them.")
    if d["consecutive"]:
        with st.expander("Between consecutive checkpoints"):
            _table(_rows(d["consecutive"], against=False))
