"""The rollout Q-estimator's cost before it runs: the estimate, a confirmation above a few seconds, progress.

The ``rollout`` estimator plays T x K x N branches a trajectory (every step, every action), so scoring a
whole dataset can take minutes. Before the scorer is made, :func:`ensure_rollout_q` finds the
trajectories whose rollout Q is not on disk yet, shows what they cost (branches, env steps, seconds
over the rate measured here or the benchmark's), asks the user to start when that is above
:data:`CONFIRM_S`, refuses above :data:`LIMIT_S`, and plays them with a progress bar (a chunk of
episodes at a time, each stored as it ends); the scorer then reads them from the cache.
"""

from __future__ import annotations

import streamlit as st

from dashboard.messages import show_error
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.metrics.rollout_q import rollout_plan

CONFIRM_S = 5.0  # above this, the user starts it
LIMIT_S = 30 * 60.0  # above this, it is not started here
_READY: set[str] = set()  # keys whose every Q is on disk (this process): later reruns skip the check


def duration(seconds: float) -> str:
    if seconds < 60:
        return f"{max(1, round(seconds))} s"
    return f"{seconds / 60:.0f} min" if seconds >= 600 else f"{seconds / 60:.1f} min"


def ensure_rollout_q(agent, dataset, choice, key: str) -> None:
    """For ``choice.q_estimator == "rollout"``: play the branches of the dataset's trajectories whose
    Q is not cached, once the user agreed to the estimated time (stops the page until then)."""
    if choice.q_estimator != "rollout" or key in _READY:
        return

    estimator, todo, cost = rollout_plan(agent, dataset, choice.q_params_dict)
    if not todo:
        _READY.add(key)
        return
    seconds = cost["seconds"]
    rate = (f"{cost['steps_per_s']:,.0f} env steps/s, as measured here" if cost["measured"]
            else f"about {cost['steps_per_s']:,.0f} env steps/s, as on a 2-core machine")
    what = (f"The rollout Q-estimator plays {cost['branches']:,} branches ({cost['branch_steps']:,} env steps) for the"
            f" {len(todo):,} episodes not computed yet: about {duration(seconds)} at {rate}.")
    if seconds > LIMIT_S:
        show_error(InvalidParameterError(f"{what} That is too long to run here."),
                   "Lower its horizon (rollout parameters in the sidebar), or choose a smaller dataset (collect"
                   " one on Bring your own).")
        st.stop()
    confirmed = st.session_state.setdefault("_rollout_confirmed", set())
    if seconds > CONFIRM_S and key not in confirmed:
        st.info(what + " Nothing runs until you start it; the results are kept on disk.", icon=":material/timer:")
        if not st.button(f"Compute the rollout Q (about {duration(seconds)})", key="rollout_start", type="primary"):
            st.stop()
        confirmed.add(key)
    with st.status(f"Playing the rollout Q's branches (about {duration(seconds)})…", expanded=True) as status:
        bar = st.progress(0.0, text=what)
        # Played a chunk of episodes at a time, each stored as it ends: a rerun mid-way keeps what is done.
        estimator.q_trajectories(todo, progress=lambda d, n: bar.progress(min(1.0, d / max(n, 1)),
                                                                          text=f"{d:,} of {n:,} branches"))
        _READY.add(key)
        status.update(label=f"Rollout Q computed for {len(todo):,} episodes", state="complete", expanded=False)
