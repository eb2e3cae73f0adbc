"""The clickable importance timeline of One trajectory and Counterfactuals: a click chooses the step."""

from __future__ import annotations

import streamlit as st

from xrl_core.explain import charts

HINT = (":material/ads_click: **Click the chart** (the I row) to choose that step. Orange rules: the critical"
        " states, #1 the most important; hover a rule for its step.")


def clickable_timeline(records: list[dict], critical: list[int], selected: int | None, key: str) -> int | None:
    """Draw the timeline with its hint; the step the user has just clicked, else None.

    The chart keeps reporting its last selection on every rerun, so a click counts once."""
    st.markdown(HINT)
    event = st.altair_chart(charts.importance_timeline(records, critical, selected), width="content",
                            on_select="rerun", key=key, selection_mode="step_pick")
    picked = (event.selection.get("step_pick") or []) if event is not None else []
    if not picked or picked[0].get("step") is None:
        return None
    clicked = int(picked[0]["step"])
    if st.session_state.get(f"_{key}_clicked") == clicked:
        return None
    st.session_state[f"_{key}_clicked"] = clicked
    return clicked
