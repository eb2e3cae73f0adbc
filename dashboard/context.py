"""The loaded context an analysis page needs: agent, dataset and scores for the selection, or a stored ranking;
the episode a page shows among its ranked ones, and who plays its branches."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import streamlit as st

from dashboard.loaders import (
    _stored_episode_inputs,
    _stored_ranking,
    cached_agent,
    cached_content_key,
    cached_dataset,
    cached_facts,
    cached_policy_source,
    cached_scorer,
    cached_scores,
    choice_to_json,
    file_sha256,
)
from dashboard.messages import show_error, user_errors
from dashboard.pages import PAGES
from dashboard.rollout_gate import ensure_rollout_q
from dashboard.selection import Selection, quoted, resolve_paths, selection, set_chosen_episode
from dashboard.session import agent_trusted, own_data
from xrl_core.agents.checkpoints import FILE_NAME
from xrl_core.envs.spec import EnvSpec, get_env_spec
from xrl_core.explain import episode_store, metric_choice, ranking_store, ui_records
from xrl_core.explain.episode_store import score_step_inputs
from xrl_core.foundations.errors import DatasetError, TrajectoryNotFoundError

if TYPE_CHECKING:  # torch-free at import: the first page of a relaunch needs no agent
    from xrl_core.agents.agent import Agent
    from xrl_core.data.dataset import Dataset, EpisodeFacts
    from xrl_core.metrics import DatasetScores, Scorer


class _ChoiceKeys:
    """The metric choice as the cache keys of the page loaders take it (shared by both contexts)."""

    @property
    def choice_json(self) -> str:
        return choice_to_json(self.choice)

    @property
    def q_params_json(self) -> str:
        return json.dumps(self.choice.q_params_dict, sort_keys=True)


@dataclass
class Context(_ChoiceKeys):
    selection: Selection
    choice: metric_choice.MetricChoice
    spec: EnvSpec
    agent: Agent
    dataset: Dataset
    agent_key: str  # the agent file's sha256
    dataset_key: str  # the dataset's path and content key
    scorer: Scorer  # shared by every session with this agent, dataset and Q-estimator (cached_scorer)
    scores: DatasetScores
    rows: list[dict]
    pick: dict

    def score_of(self, episode_id: int):
        """The per-step scores (xrl_core.metrics.TrajectoryScore) of one episode."""
        return self.scores.by_id(int(episode_id))

    def trajectory(self, episode_id: int):
        return self.dataset.by_id(int(episode_id))


def require_own_data(sel: Selection) -> None:
    if sel.source == "own" and own_data(sel.env_id) is None:
        show_error(DatasetError(f"you have no dataset of your own for {sel.env_id} yet"),
                   "Upload an agent and collect a dataset (or upload one) on the Bring your own page.")
        st.page_link(PAGES["byo"], label="Go to Bring your own", icon=":material/upload:")
        st.stop()


def selection_files(sel: Selection):
    """The validated choice, the file paths and their sha256s."""
    choice = sel.choice()
    agent_path, dataset_path = resolve_paths(sel)
    try:
        agent_sha, dataset_sha = file_sha256(agent_path), file_sha256(dataset_path)
    except OSError as exc:  # an upload folder removed under a long-idle session, say
        raise DatasetError(f"{exc.filename or 'a file'} is gone ({exc.strerror}); upload it again") from None
    return choice, agent_path, agent_sha, dataset_path, dataset_sha


def _inputs(sel: Selection):
    """The validated choice, the agent's path, what keys it, the dataset (read whole) and what keys it."""
    choice, agent_path, agent_sha, dataset_path, dataset_sha = selection_files(sel)
    dataset = cached_dataset(dataset_path, sel.env_id, dataset_sha)
    return choice, agent_path, agent_sha, dataset, f"{dataset_path}:{cached_content_key(dataset_path, sel.env_id, dataset_sha)}"


def load_context() -> Context:
    """Agent, dataset and scores for the sidebar selection; a user error is shown and stops the page."""
    sel = selection()
    require_own_data(sel)
    with user_errors():
        choice, agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
        agent = cached_agent(agent_path, sel.env_id, agent_sha, agent_trusted(agent_sha))
        q_params_json = json.dumps(choice.q_params_dict, sort_keys=True)
        ensure_rollout_q(agent, dataset, choice, f"{agent_sha}:{dataset_key}:{q_params_json}")  # its cost, first
        scorer = cached_scorer(agent, dataset, agent_sha, dataset_key, choice.q_estimator, q_params_json)
        scores = cached_scores(scorer, agent_sha, dataset_key, choice_to_json(choice))
        rows = _ranking_rows(agent_sha, dataset_key, choice, dataset, scores)
        pick = ui_records.pick_record(rows, sel.top_k)
    return Context(sel, choice, agent.spec, agent, dataset, agent_sha, dataset_key, scorer, scores, rows, pick)


def _ranking_rows(agent_sha: str, dataset_key: str, choice, dataset, scores) -> list[dict]:
    """The ranking's rows: the stored ranking's where there is one (shipped or cached, what the Overview
    shows), so every page shows one I_tau per episode (issue 27); else made from the scores."""
    key = ranking_store.ranking_cache_key(agent_sha, dataset_key.rsplit(":", 1)[1], choice)
    stored = _stored_ranking(key)
    return stored["rows"] if stored and stored.get("rows") else ui_records.ranking_records(dataset, scores)


@dataclass
class RankingView:
    """What the Overview and the ranking need: no agent, when the ranking was computed before."""

    selection: Selection
    choice: metric_choice.MetricChoice
    spec: EnvSpec
    dataset: EpisodeFacts  # the per-episode scalars (what the Overview summarises), no steps
    rows: list[dict]
    pick: dict
    record: dict
    content_key: str = ""  # the dataset's content key
    q_coverage: dict | None = None  # baselines.dq_coverage (None in a ranking stored before it was recorded)


def load_ranking() -> RankingView:
    """The ranking of the sidebar selection, from the disk cache when it was computed before.

    A stored ranking needs neither torch nor the agent, so the first page is quick on a relaunch; a
    page then calls :func:`warm_up` at its end to load the agent in the background for the next page.
    """
    sel = selection()
    require_own_data(sel)
    with user_errors():
        # The episode scalars and the content key only: a stored ranking needs no step decoded.
        choice, _agent_path, agent_sha, dataset_path, dataset_sha = selection_files(sel)
        facts = cached_facts(dataset_path, sel.env_id, dataset_sha)
        content = cached_content_key(dataset_path, sel.env_id, dataset_sha)
        key = ranking_store.ranking_cache_key(agent_sha, content, choice)
        stored = _stored_ranking(key)
        if stored is None or not stored.get("rows"):
            ctx = load_context()
            stored = ranking_store.cached_ranking(key, lambda: ranking_store.ranking_payload(ctx.dataset, ctx.scores,
                                                                                            ctx.rows))
            _stored_ranking.clear()
        rows = stored["rows"]
        pick = ui_records.pick_record(rows, sel.top_k)
    return RankingView(sel, choice, get_env_spec(sel.env_id), facts, rows, pick, stored.get("record", {}), content,
                       stored.get("q_coverage"))


class EpisodeContext(_ChoiceKeys):
    """What a page showing one episode needs, without the agent where it can: the ranking's rows (stored),
    the dataset, and the stored Q, V and pi of the top-ranked episodes (xrl_core.explain.episode_store).

    An episode without stored inputs, or any attribute of :class:`Context` not held here (the agent, the
    scorer, the scores), loads the full context (:func:`load_context`) on first use: same figures, its
    usual cost then.
    """

    def __init__(self, sel: Selection, choice, dataset, agent_key: str, dataset_key: str, rows: list[dict],
                 pick: dict, stored: dict) -> None:
        self.selection, self.choice, self.dataset = sel, choice, dataset
        self.spec = get_env_spec(sel.env_id)
        self.agent_key, self.dataset_key, self.rows, self.pick = agent_key, dataset_key, rows, pick
        self._stored = stored
        self._scores: dict = {}
        self._full: Context | None = None

    @property
    def full(self) -> Context:
        if self._full is None:
            self._full = load_context()
        return self._full

    @property
    def is_light(self) -> bool:
        """True while nothing has needed the agent."""
        return self._full is None

    def __getattr__(self, name: str):  # the agent, the scorer, the scores...: the full context's
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.full, name)

    def trajectory(self, episode_id: int):
        return self.dataset.by_id(int(episode_id))

    def score_of(self, episode_id: int):
        """The episode's scores from its stored inputs (the Scorer's bit for bit), else the full context's."""
        episode_id = int(episode_id)
        if episode_id not in self._scores:
            inputs = episode_store.stored_step_inputs(self._stored, self.spec, self.trajectory(episode_id))
            if inputs is None:
                return self.full.score_of(episode_id)
            self._scores[episode_id] = score_step_inputs(inputs, self.choice, self.trajectory(episode_id), self.spec)
        return self._scores[episode_id]


def load_episode_context() -> "EpisodeContext | Context":
    """The context of a page that shows one episode: light (:class:`EpisodeContext`) where the selection's
    ranking and the inputs of its pick are stored (the bundled datasets ship both), else :func:`load_context`."""
    sel = selection()
    require_own_data(sel)
    if sel.q_estimator == "rollout":  # its branches are played only once asked (rollout_gate)
        return load_context()
    with user_errors():
        choice, _agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
        content = dataset_key.rsplit(":", 1)[1]
        stored = _stored_ranking(ranking_store.ranking_cache_key(agent_sha, content, choice))
        inputs = _stored_episode_inputs(episode_store.episode_inputs_key(agent_sha, content, choice.q_estimator,
                                                                         choice.q_params_dict))
    if not stored or not stored.get("rows") or inputs is None:
        return load_context()
    rows = stored["rows"]
    pick = ui_records.pick_record(rows, sel.top_k)
    if str(int(pick["episode_id"])) not in inputs["episodes"]:
        return load_context()
    return EpisodeContext(sel, choice, dataset, agent_sha, dataset_key, rows, pick, inputs)


_WARMED: set = set()
# The warm-up waits for the app to be quiet (no script run for WARM_UP_QUIET_S): importing torch holds the
# interpreter's lock for seconds, and a warm-up started at once slowed the page's own first view in the browser
# (its media, its chart component and the reruns they ask for are served by the same process): One trajectory
# 15-24 s with it, 9-11 s without, on a fresh server at load 7-10 (2026-12-22, bench_fresh_server.py).
WARM_UP_QUIET_S = 2.0
WARM_UP_MAX_WAIT_S = 30.0
_LAST_RUN = [0.0]


def note_run() -> None:
    """A script run started or ended (app.py): the warm-up waits until none has for a while."""
    _LAST_RUN[0] = time.monotonic()


def _wait_until_quiet() -> None:
    started = time.monotonic()
    while time.monotonic() - started < WARM_UP_MAX_WAIT_S:
        idle = time.monotonic() - _LAST_RUN[0]
        if idle >= WARM_UP_QUIET_S:
            return
        time.sleep(WARM_UP_QUIET_S - idle)


def warm_up(sel: Selection) -> None:
    """Load the agent and fit the scorer in a background thread (once per selection and process), once the app
    has been quiet for :data:`WARM_UP_QUIET_S` (the page that asked has been drawn)."""
    key = (sel.env_id, sel.source, sel.q_estimator, sel.q_values)
    if key in _WARMED or sel.q_estimator == "rollout":  # rollout plays its branches only once asked (rollout_gate)
        return
    _WARMED.add(key)
    trusted = set(st.session_state.get("_trusted_agents", set()))  # the thread has no session state

    def work() -> None:
        _wait_until_quiet()
        try:
            choice, agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
            agent = cached_agent(agent_path, sel.env_id, agent_sha, agent_sha in trusted)
            cached_scorer(agent, dataset, agent_sha, dataset_key, choice.q_estimator,
                          json.dumps(choice.q_params_dict, sort_keys=True))
        except Exception:  # the page that needs it will load it again and show the error there
            _WARMED.discard(key)

    note_run()  # the page that asks is still drawing
    threading.Thread(target=work, name="xrl-warm-up", daemon=True).start()


def policy_source(ctx: Context, choice: str | None):
    """The checked policy choice for the context's dataset; None: the default (episode where it can)."""
    checkpoints_key = "none"
    if ctx.dataset.has_checkpoints and ctx.dataset.path is not None:
        path = ctx.dataset.path.parent / (ctx.dataset.checkpoints or {}).get("file", FILE_NAME)
        if path.exists():
            checkpoints_key = file_sha256(str(path))
    return cached_policy_source(ctx.agent, ctx.dataset, ctx.agent_key, ctx.dataset_key, checkpoints_key,
                                choice or ("episode" if ctx.dataset.has_checkpoints else "final"))


def chosen_episode(ctx: Context) -> int:
    """The episode the user last picked (on any page), else the paper's pick."""
    ids = {r["episode_id"] for r in ctx.rows}
    ep = st.session_state.get("chosen_episode")
    return int(ep) if ep in ids else int(ctx.pick["episode_id"])


def episode_picker(ctx: Context, key: str, label: str = "Trajectory") -> int:
    """A selectbox over the ranked episodes that remembers the choice across pages.

    A deep link ``?episode=ID`` picks an episode too; an id the dataset does not hold is shown as an error.
    """
    wanted = st.session_state.pop("_url_episode", None)
    if wanted is not None:
        try:
            ctx.trajectory(int(wanted))
            set_chosen_episode(int(wanted), keep_step=True)
            st.session_state.pop(key, None)
        except ValueError:
            show_error(TrajectoryNotFoundError(f"episode {quoted(wanted)} is not a number"))
        except TrajectoryNotFoundError as exc:
            show_error(exc)
    by_id = {r["episode_id"]: r for r in ctx.rows}
    ids = [r["episode_id"] for r in ctx.rows]
    current = chosen_episode(ctx)
    if st.session_state.get(key) not in by_id or st.session_state.get(key) != current:
        st.session_state.pop(key, None)

    def fmt(ep: int) -> str:
        r = by_id[ep]
        star = " · paper's pick" if ep == ctx.pick["episode_id"] else ""
        return f"#{r['rank']}  episode {ep} · return {r['return']:.1f} · {r['length']} steps · {r['outcome']}{star}"

    ep = st.selectbox(label, ids, index=ids.index(current), key=key, format_func=fmt,
                      on_change=lambda: set_chosen_episode(st.session_state[key]),
                      help="Ranked by importance (most important first).")
    set_chosen_episode(ep)
    return int(ep)
