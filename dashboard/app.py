"""xrl dashboard: `streamlit run dashboard/app.py` (from the repository root).

A thin entry: the shared sidebar, then the page the user chose. Each page is one file under
``dashboard/views/``; all analysis lives in ``xrl_core``. The folder is not called ``pages/``: Streamlit
treats a ``pages/`` folder next to the entry script as its older multipage layout, and then reruns
a page without this entry script (so without the sidebar), which fights ``st.navigation``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ICON = Path(__file__).resolve().parent / "static" / "icon.svg"
if str(ROOT) not in sys.path:  # run as a script: make xrl_core and dashboard importable
    sys.path.insert(0, str(ROOT))


def main() -> None:
    import streamlit as st

    # The icon is a local SVG, sent inline: a :material/...: icon is fetched from a font CDN (fails offline),
    # and an emoji costs the first page 0.3 s (Streamlit loads its whole emoji table to recognise one).
    # A Path, not a str: Streamlit tests every string for being an emoji first.
    st.set_page_config(page_title="xrl · Know your trajectory", page_icon=ICON, layout="wide")
    loading = st.empty()  # something to read at once on a session's first run: importing the core takes seconds
    if "_selection" not in st.session_state:
        loading.markdown("## Know your trajectory\nLoading xrl…")
    from dashboard import context, messages, pages, selection
    from xrl_core.foundations.plugins import load_plugins

    with messages.user_errors():
        load_plugins()  # a user's own metrics, estimators and envs (XRL_PLUGINS, entry points)
    P = pages.PAGES
    navigation = st.navigation(
        {
            "Explain": [
                st.Page(P["overview"], title="Overview", icon=":material/home:", default=True),
                st.Page(P["guided"], title="Guided demo", icon=":material/auto_stories:"),
                st.Page(P["compare"], title="Metric comparison", icon=":material/table_chart:"),
                st.Page(P["ranking"], title="Ranked trajectories", icon=":material/format_list_numbered:"),
                st.Page(P["trajectory"], title="One trajectory", icon=":material/timeline:"),
                st.Page(P["counterfactuals"], title="Counterfactuals", icon=":material/call_split:"),
                st.Page(P["fidelity"], title="Can I trust this metric?", icon=":material/verified:"),
                st.Page(P["training"], title="Across training", icon=":material/history:"),
            ],
            "Your data": [
                st.Page(P["byo"], title="Bring your own", icon=":material/upload:"),
                st.Page(P["downloads"], title="Downloads", icon=":material/download:"),
            ],
        }
    )
    st.session_state["_selection"] = selection.sidebar()
    selection.keep_page_widgets()
    loading.empty()
    context.note_run()  # a background warm-up waits for the runs to go quiet (context.warm_up)
    try:
        navigation.run()
    finally:
        context.note_run()


# Streamlit runs this file as __main__. Worker processes started with "spawn" (xrl_core.engines.executors picks it
# where neither fork nor a forkserver exists) re-import the parent's __main__ as "__mp_main__"; they must
# not build the app.
if __name__ != "__mp_main__":
    main()
