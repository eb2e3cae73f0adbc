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
if str(ROOT) not in sys.path:  # run as a script: make xrl_core and dashboard importable
    sys.path.insert(0, str(ROOT))


def main() -> None:
    import streamlit as st

    from dashboard import state
    from xrl_core.plugins import load_plugins

    with state.user_errors():
        load_plugins()  # a user's own metrics, estimators and envs (XRL_PLUGINS, entry points)
    st.set_page_config(page_title="xrl · Know your trajectory", page_icon=":material/rocket_launch:", layout="wide")
    P = state.PAGES
    navigation = st.navigation(
        {
            "Explain": [
                st.Page(P["overview"], title="Overview", icon=":material/home:", default=True),
                st.Page(P["guided"], title="Guided demo", icon=":material/auto_stories:"),
                st.Page(P["compare"], title="Metric comparison", icon=":material/table_chart:"),
                st.Page(P["ranking"], title="Ranked trajectories", icon=":material/format_list_numbered:"),
                st.Page(P["trajectory"], title="One trajectory", icon=":material/timeline:"),
                st.Page(P["counterfactuals"], title="Counterfactuals", icon=":material/call_split:"),
            ],
            "Your data": [
                st.Page(P["byo"], title="Bring your own", icon=":material/upload:"),
                st.Page(P["downloads"], title="Downloads", icon=":material/download:"),
            ],
        }
    )
    st.session_state["_selection"] = state.sidebar()
    navigation.run()


# Streamlit runs this file as __main__. Worker processes started with "spawn" (the video renderer
# uses them) re-import the parent's __main__ as "__mp_main__"; they must not build the app.
if __name__ != "__mp_main__":
    main()
