"""Shared by the Overview and the Metric comparison: bootstrap intervals on request, and the
V(s_final) warning. The computing lives in xrl_core.metrics.intervals and xrl_core.explain.ui_records."""

from __future__ import annotations

from collections.abc import Callable

import streamlit as st

DEFAULT_DRAWS = 20


def intervals_controls(prefix: str, key: str, compute: Callable[[int, int, Callable[[int, int], None]], object]):
    """Draws and seed inputs and a button; the intervals computed for ``key`` (the selection), or None.

    ``compute(draws, seed, progress)`` returns an :class:`xrl_core.metrics.intervals.Intervals`; it
    runs only when the button is pressed, with an ``st.progress`` bar, and its result is kept in the
    session until the selection changes.
    """
    with st.container(border=True):
        st.markdown("**Intervals** (bootstrap: 5-95% over resamples of the dataset's episodes with replacement,"
                    " the Q-estimator refitted on each)")
        cols = st.columns([1, 1, 2], vertical_alignment="bottom")
        draws = int(cols[0].number_input("Draws", min_value=2, max_value=500, value=DEFAULT_DRAWS, step=1,
                                         key=f"{prefix}_draws",
                                         help="How many bootstrap resamples: each draws as many episodes as the"
                                              " dataset holds, with replacement."))
        seed = int(cols[1].number_input("Seed", min_value=0, max_value=2**31 - 1, value=0, step=1, key=f"{prefix}_seed",
                                        help="Same seed, same draws, same numbers."))
        wanted = (key, draws, seed)
        if cols[2].button("Compute intervals", key=f"{prefix}_intervals", icon=":material/bar_chart:"):
            bar = st.progress(0.0, text=f"Draw 0 of {draws}")

            def progress(done: int, total: int) -> None:
                bar.progress(done / max(total, 1), text=f"Draw {done} of {total}")

            result = compute(draws, seed, progress)
            bar.empty()
            st.session_state[f"{prefix}_result"] = (wanted, result)
        stored = st.session_state.get(f"{prefix}_result")
        if stored is not None and stored[0] == wanted:
            iv = stored[1]
            st.caption(f"Computed: {iv.draws} draws of {iv.episodes} episodes each (seed {iv.seed}). Each interval"
                       " contains the dataset's own figure: an interval marked * did not reach it and was widened to"
                       " it (the figure is biased under resampling).")
            return iv
        st.caption("Not computed for this selection yet.")
        return None


def v_final_warning(label: str, v_final: dict | None) -> None:
    """``st.warning`` when the top k all lie in the lowest 5% of |V(s_final)|."""
    if v_final and v_final.get("warning"):
        st.warning(f"**{label}**: {v_final['warning']}.", icon=":material/warning:")


def coverage_warning(label: str, q_coverage: dict | None) -> None:
    """``st.warning`` when dQ = 0 at more than half the steps (the ranking rests on the others)."""
    if q_coverage and q_coverage.get("warning"):
        st.warning(f"**{label}**: {q_coverage['warning']}.", icon=":material/warning:")
