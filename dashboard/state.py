"""What every page shares: the sidebar selection, cached loaders and the way errors are shown.

Agents are cached with ``st.cache_resource`` (loaded once, never mutated); datasets, scores and
comparisons with ``st.cache_data``, keyed by the widget values passed in as arguments. Objects
that cannot be hashed (the agent, the dataset) go in as ``_``-prefixed arguments next to a
content key that stands for them.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import streamlit as st

from dashboard import glossary
from xrl_core import (
    metric_choice,
    metric_comparison,
    metrics,
    ranking_store,
    ui_records,
    uploads,
)
from xrl_core.checkpoints import CheckpointError
from xrl_core.envs import ENVS, get_env_spec
from xrl_core.errors import (
    AgentLoadError,
    AssetNotFoundError,
    DatasetError,
    InvalidParameterError,
    MissingDependencyError,
    ReplayMismatchError,
    SpaceMismatchError,
    StepOutOfRangeError,
    TrajectoryNotFoundError,
    UnknownNameError,
    UnsupportedFormatError,
    UnsupportedSpaceError,
    XRLError,
)

DEFAULT_ENV = "LunarLander-v3"
AGENT_UPLOAD_LIMIT_MB = 50
DATASET_UPLOAD_LIMIT_MB = 150
SOURCES = ("training", "frozen", "own")
SOURCE_LABELS = {
    "training": "Bundled: recorded during training",
    "frozen": "Bundled: the final agent (frozen)",
    "own": "Your own (from Bring your own)",
}
PAGES = {
    "overview": "views/overview.py",
    "guided": "views/guided.py",
    "compare": "views/compare.py",
    "ranking": "views/ranking.py",
    "trajectory": "views/trajectory.py",
    "counterfactuals": "views/counterfactuals.py",
    "fidelity": "views/fidelity.py",
    "byo": "views/bring_your_own.py",
    "downloads": "views/downloads.py",
}

HINTS: list[tuple[type, str]] = [
    (SpaceMismatchError, "Pick the environment the agent was trained on in the sidebar, or upload an agent for this one."),
    (AgentLoadError, "Upload the .zip written by stable-baselines3's model.save() (PPO, A2C or DQN)."),
    (TrajectoryNotFoundError, "Pick an episode from the Ranked trajectories page; ids are listed there."),
    # Before DatasetError, its base class, so the more precise hint wins.
    (CheckpointError, "Choose 'the final agent' to play the branches, or keep the training run's checkpoints.npz"
                      " beside its dataset."),
    (DatasetError, "Use a Parquet dataset written by xrl, or collect one on the Bring your own page."),
    (AssetNotFoundError, "Choose another dataset in the sidebar, or rebuild the bundled assets (docs/ASSETS.md)."),
    (StepOutOfRangeError, "Choose a step between 0 and the trajectory's length minus one."),
    (InvalidParameterError, "Change the value in the sidebar or the form above; the limits are in the help text."),
    (UnknownNameError, "Choose one of the names offered in the sidebar."),
    (UnsupportedSpaceError, "Choose another Q-estimator (tabular works for every agent)."),
    (ReplayMismatchError, "The dataset was recorded with another environment version; re-collect it on Bring your own."),
    (MissingDependencyError, "Install the package named above into the app's Python environment."),
    (UnsupportedFormatError, "Use one of the formats listed above."),
]



# The core's messages are written for the command line and may name its flags; the app says where
# to click instead. Specific wordings first; any flag left is then named without its dashes.
UI_WORDING: list[tuple[str, str]] = [
    (r"use --q-estimator (\w+) or (\w+)", r"choose the \1 or \2 Q-estimator in the sidebar"),
    (r",? ?pass --trust-agent", ", tick 'I trust this file' on the Bring your own page"),
    (r"(branch with |use )?--policy final", "let the final agent play the branches"),
    (r"pass --checkpoints FILE|\(--checkpoints FILE\)", "keep the run's checkpoints.npz beside its dataset"),
    (r" ?\(--agent\)", ""),
    (r"use --env ([\w.-]+)", r"choose \1 in the sidebar"),
    (r" ?\(--algo [^)]*\)|;? ?if it is another algorithm pass --algo", ""),
    (r"loosen or drop --filter", "loosen the filter"),
    (r"`?xrl collect( --verify)?`?", "the Bring your own page"),
    (r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", " ")),
]


def ui_message(text: str) -> str:
    """A core error message in the app's words: no command-line flags (the CLI keeps its own)."""
    import re

    for pattern, repl in UI_WORDING:
        text = re.sub(pattern, repl, text)
    return text


def hint_for(exc: BaseException) -> str:
    for cls, hint in HINTS:
        if isinstance(exc, cls):
            return hint
    return "Check the selection in the sidebar and try again."


def show_error(exc: BaseException, hint: str | None = None, where=st) -> None:
    """A user-caused error as ``st.error`` with a hint; never a traceback.

    Server paths of uploaded files are shown as the names they were uploaded under, and the text is
    escaped, so a file name cannot inject markdown (links, images) into the page.
    """
    where.error(uploads.safe_markdown(ui_message(public_message(str(exc) or type(exc).__name__))),
                icon=":material/error:")
    where.caption(f"Hint: {hint or hint_for(exc)}")


def public_message(text: str) -> str:
    """``text`` with every uploaded file's server path replaced by its uploaded name."""
    names = st.session_state.get("_upload_names", {})
    for path in sorted(names, key=len, reverse=True):
        text = text.replace(path, names[path])
    d = st.session_state.get("_session_dir")
    if d:
        text = text.replace(str(d) + os.sep, "")
    return text


def remember_upload(path: str, name: str) -> None:
    names = dict(st.session_state.get("_upload_names", {}))
    names[str(path)] = name
    st.session_state["_upload_names"] = names


def trust_agent(sha256: str) -> None:
    """The user ticked "I trust this file" for the agent of this content: SB3's own loader may read it."""
    st.session_state["_trusted_agents"] = set(st.session_state.get("_trusted_agents", set())) | {sha256}


def agent_trusted(sha256: str) -> bool:
    return sha256 in st.session_state.get("_trusted_agents", set())


@contextmanager
def user_errors(hint: str | None = None, stop: bool = True, where=st):
    """Show an :class:`XRLError` raised inside the block with a hint, then stop the page (or carry on)."""
    try:
        yield
    except XRLError as exc:
        show_error(exc, hint, where)
        if stop:
            st.stop()


# -- cached loaders ------------------------------------------------------------------------------
@st.cache_resource(show_spinner="Loading the agent…", max_entries=8)
def cached_agent(path: str, env_id: str, sha256: str, trust: bool = False):
    """``sha256`` keys the cache by file content, so a re-uploaded file with the same name reloads.

    Without ``trust`` the restricted loader reads the file (nothing in it runs)."""
    from xrl_core.agents import load_agent

    return load_agent(path, env_id, trust=trust)


@st.cache_data(show_spinner="Reading the dataset…", max_entries=8)
def cached_dataset(path: str, env_id: str, sha256: str):
    """``sha256`` (of the file's bytes) keys the cache: a file rewritten in place is read again."""
    from xrl_core.dataset import load_dataset

    return load_dataset(path, env_id)


@st.cache_resource(show_spinner="Fitting the Q-estimator…", max_entries=8)
def cached_scorer(_agent, _dataset, agent_key: str, dataset_key: str, q_estimator: str, q_params_json: str):
    """The fitted Q-estimator for the dataset; shared by every metric, so changing the metric does not refit."""
    choice = metric_choice.MetricChoice.make(q_estimator=q_estimator, q_params=json.loads(q_params_json))
    scorer = metric_choice.make_scorer(_agent, _dataset, choice)
    if _dataset.trajectories:
        scorer.inputs(_dataset.trajectories[0])  # fill its per-trajectory arrays now, before sessions share it
    return scorer


@st.cache_data(show_spinner="Scoring every trajectory…", max_entries=16)
def cached_scores(_scorer, agent_key: str, dataset_key: str, choice_json: str):
    return metric_choice.score_choice(_scorer, choice_from_json(choice_json))


@st.cache_data(show_spinner="Scoring the dataset with every metric…", max_entries=8)
def cached_comparison(_scorer, agent_key: str, dataset_key: str, q_estimator: str, q_params_json: str,
                      top_k: int, aggregate: str):
    return metric_comparison.compare_metrics(_scorer, top_k, aggregate)


@st.cache_resource(show_spinner=False, max_entries=8)
def cached_policy_source(_agent, _dataset, agent_key: str, dataset_key: str, checkpoints_key: str, choice: str):
    """Who plays the branches (xrl_core.policies), checked against the dataset once per choice."""
    from xrl_core.policies import resolve_policy_source

    return resolve_policy_source(_agent, _dataset, choice)


def policy_source(ctx: Context, choice: str | None):
    """The checked policy choice for the context's dataset; None: the default (episode where it can)."""
    from xrl_core.checkpoints import FILE_NAME

    checkpoints_key = "none"
    if ctx.dataset.has_checkpoints and ctx.dataset.path is not None:
        path = ctx.dataset.path.parent / (ctx.dataset.checkpoints or {}).get("file", FILE_NAME)
        if path.exists():
            checkpoints_key = file_sha256(str(path))
    return cached_policy_source(ctx.agent, ctx.dataset, ctx.agent_key, ctx.dataset_key, checkpoints_key,
                                choice or ("episode" if ctx.dataset.has_checkpoints else "final"))


def file_sha256(path: str) -> str:
    """A file's identity is its content: hashed on every run (milliseconds for the bundled files), never
    path + mtime + size, which a rewritten file can keep."""
    from xrl_core.io import file_sha256 as sha

    return sha(path)


def choice_to_json(choice: metric_choice.MetricChoice) -> str:
    return json.dumps(choice.to_dict(), sort_keys=True)


def choice_from_json(text: str) -> metric_choice.MetricChoice:
    return metric_choice.MetricChoice.from_dict(json.loads(text))


# -- the sidebar ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Selection:
    env_id: str
    source: str
    metric: str
    metric_values: tuple  # (name, raw widget value) pairs
    q_estimator: str
    q_values: tuple
    top_k: int

    def choice(self) -> metric_choice.MetricChoice:
        """The validated metric choice; bad parameter values raise InvalidParameterError."""
        return metric_choice.MetricChoice.make(self.metric, _clean(self.metric_values), self.q_estimator, _clean(self.q_values))


def _clean(values: tuple) -> dict:
    # Empty text boxes mean "derived from the data" (None) for optional parameters.
    return {k: (None if isinstance(v, str) and not v.strip() else v) for k, v in values}


def _float_step(default) -> float:
    x = abs(float(default)) if default else 1.0
    return float(f"{x / 10:.1g}") if x < 1 else 0.1 if x < 10 else 1.0


def param_widget(spec: dict, key: str, where) -> object:
    """One widget drawn from a parameter declaration (xrl_core.metrics.params.ParamSpec.to_dict())."""
    kind, name, help_ = spec["kind"], spec["name"], spec.get("help") or None
    default = spec["default"]
    if kind == "choice":
        choices = list(spec["choices"])
        return where.selectbox(name, choices, index=choices.index(default), key=key, help=help_)
    if kind == "int":
        return where.number_input(name, min_value=None if spec["min"] is None else int(spec["min"]),
                                  max_value=None if spec["max"] is None else int(spec["max"]),
                                  value=int(default), step=1, key=key, help=help_)
    if kind == "float":
        return where.number_input(name, min_value=None if spec["min"] is None else float(spec["min"]),
                                  max_value=None if spec["max"] is None else float(spec["max"]),
                                  value=float(default), step=_float_step(default), format="%g", key=key, help=help_)
    # optional_float and float_pair: free text, checked by the declaration; empty means the default.
    shown = "" if default is None else (",".join(str(x) for x in default) if isinstance(default, (list, tuple)) else str(default))
    placeholder = "auto (from the data)" if kind == "optional_float" else "low,high (empty: auto)"
    return where.text_input(name, value=shown, placeholder=placeholder, key=key, help=help_)


# -- the selection in the URL ----------------------------------------------------------------------
# Every view is a deep link: ``/<page>?env=..&dataset=..&metric=..&episode=..&step=..``. The session
# holds the selection; the URL mirrors it. A value in the URL that differs from what this session
# last wrote there came from outside (an opened link, an edited address) and is applied once.
URL_WIDGETS = {"env": "env", "dataset": "dataset_source", "metric": "metric"}
URL_PARAMS = ("env", "dataset", "metric", "episode", "step")


def _apply_url(options: dict[str, list[str]]) -> None:
    written = st.session_state.setdefault("_url_written", {})
    problems = st.session_state.setdefault("_url_problems", [])
    for param in URL_PARAMS:
        value = st.query_params.get(param)
        if value is None or written.get(param) == value:
            continue
        written[param] = value
        if param in URL_WIDGETS:
            if value in options[param]:
                st.session_state[URL_WIDGETS[param]] = value
            else:
                problems.append(f"The link's {param} {value!r} is not one of {', '.join(options[param])};"
                                " the sidebar keeps its choice.")
        elif param == "episode":
            st.session_state["_url_episode"] = value
            st.session_state.pop("chosen_step", None)
        else:
            try:
                st.session_state["chosen_step"] = int(value)
            except ValueError:
                problems.append(f"The link's step {value!r} is not a number.")


def _write_url(param: str, value) -> None:
    written = st.session_state.setdefault("_url_written", {})
    if value is None:
        if param in st.query_params:
            del st.query_params[param]
        written.pop(param, None)
        return
    value = str(value)
    if st.query_params.get(param) != value:
        st.query_params[param] = value
    written[param] = value


def _write_selection_url() -> None:
    """The whole selection into the URL (a page switch may have dropped it)."""
    for param, key in URL_WIDGETS.items():
        _write_url(param, st.session_state.get(key))
    pending = st.session_state.get("_url_episode")
    episode = st.session_state.get("chosen_episode") if pending is None else pending
    if episode is not None:
        _write_url("episode", episode)
    _write_url("step", st.session_state.get("chosen_step"))


def link_params(**overrides) -> dict[str, str]:
    """The selection as query parameters for a link to another page (``st.page_link(query_params=...)``),
    so the link also works opened in a new tab."""
    params = {k: v for k, v in st.session_state.get("_url_written", {}).items() if v is not None}
    params.update({k: str(v) for k, v in overrides.items() if v is not None})
    return params


@st.cache_data(show_spinner=False, max_entries=16)
def _agent_algorithm(path: str, sha256: str) -> str:
    """PPO, A2C or DQN, read from the zip's JSON entry (nothing unpickled, no torch)."""
    from xrl_core.agent_zip import read_zip_data
    from xrl_core.agents import detect_algorithm

    return detect_algorithm(read_zip_data(path))


def runnable_q_estimators(env_id: str, source: str) -> dict[str, str | None]:
    """Per Q-estimator, why it cannot run on the selection's agent and dataset (None: it can).

    When the files cannot be read, every estimator is offered: the page then shows that error."""
    names = [d["name"] for d in metric_choice.q_estimator_declarations()]
    try:
        sel = Selection(env_id, source, metrics.DEFAULT_METRIC, (), metric_choice.DEFAULT_Q_ESTIMATOR, (), 1)
        agent_path, dataset_path = resolve_paths(sel)
        algorithm = _agent_algorithm(agent_path, file_sha256(agent_path))
        dataset = cached_dataset(dataset_path, env_id, file_sha256(dataset_path))
    except (XRLError, OSError):
        return {name: None for name in names}
    return metric_choice.runnable_q_estimators(algorithm, dataset.total_steps)


def _forget_episode() -> None:
    """Another env or dataset: its episode ids are others, so the episode and step chosen go."""
    for key in ("chosen_episode", "chosen_step", "_url_episode"):
        st.session_state.pop(key, None)
    for param in ("episode", "step"):
        _write_url(param, None)


def sidebar() -> Selection:
    """Draw the shared selection in the sidebar and return it (called by app.py on every run)."""
    sb = st.sidebar
    envs = ENVS.names()
    decls = {d["name"]: d for d in metric_choice.metric_declarations()}
    names = list(decls)
    _apply_url({"env": envs, "dataset": list(SOURCES), "metric": names})
    if st.session_state.pop("switch_to_own", False):
        st.session_state["dataset_source"] = "own"
    for key, default in (("env", DEFAULT_ENV), ("dataset_source", SOURCES[0]), ("metric", metrics.DEFAULT_METRIC)):
        st.session_state.setdefault(key, default)
    for problem in st.session_state.pop("_url_problems", []):
        sb.warning(problem, icon=":material/link_off:")
    sb.selectbox("Environment", envs, key="env", on_change=_forget_episode,
                 help="The Gymnasium environment; each has a bundled agent and datasets.")
    env_id = st.session_state["env"]
    sb.radio("Dataset", SOURCES, format_func=SOURCE_LABELS.get, key="dataset_source", on_change=_forget_episode,
             help="Episodes recorded while the agent learned (good and bad behaviour), the final agent's episodes,"
                  " or a dataset you collected or uploaded.")
    sb.selectbox("Metric (radical term R)", names, key="metric",
                 format_func=lambda n: f"{n} · {decls[n]['title']}" if decls[n]["title"] else n,
                 help=glossary.METRIC)
    metric = st.session_state["metric"]
    decl = decls[metric]
    sb.caption(f"R(s,a) = {decl['formula']}")
    metric_values = []
    if decl["params"]:
        with sb.expander(f"{metric} parameters", expanded=bool(decl.get("primary"))):
            for p in decl["params"]:
                metric_values.append((p["name"], param_widget(p, f"metric.{metric}.{p['name']}", st)))
    q_decls = {d["name"]: d for d in metric_choice.q_estimator_declarations()}
    why_not = runnable_q_estimators(env_id, st.session_state["dataset_source"])
    q_names = [n for n in q_decls if why_not.get(n) is None]
    if st.session_state.get("q_estimator") not in q_names:
        st.session_state["q_estimator"] = metric_choice.DEFAULT_Q_ESTIMATOR
    left_out = "; ".join(f"{n} {why}" for n, why in why_not.items() if why)
    sb.selectbox("Q-estimator", q_names, key="q_estimator",
                 help="tabular: the paper's binned Q-table from the critic; lookahead: exact one-step branching"
                      " (slow, small datasets only); native: a DQN's own Q-network."
                      + (f" Not offered here: {left_out}." if left_out else ""))
    q_name = st.session_state["q_estimator"]
    q_values = []
    if q_decls[q_name]["params"]:
        with sb.expander(f"{q_name} parameters"):
            for p in q_decls[q_name]["params"]:
                q_values.append((p["name"], param_widget(p, f"q.{q_name}.{p['name']}", st)))
    sb.number_input("Top-k", min_value=1, max_value=100, value=metrics.DEFAULT_TOP_K, step=1, key="top_k",
                    help="The paper explains the best-outcome trajectory among the k most important ones.")
    spec = get_env_spec(env_id)
    if spec.is_continuous:
        with sb.expander("Action grid (continuous actions)"):
            st.caption("Max/min over actions, probabilities and counterfactual alternatives use these grid points.")
            st.dataframe([{"index": i, "action": ", ".join(f"{float(x):+.1f}" for x in a), "name": n}
                          for i, (a, n) in enumerate(zip(spec.action_grid, spec.action_names))], hide_index=True)
    _write_selection_url()
    return Selection(env_id, st.session_state["dataset_source"], metric, tuple(metric_values), q_name,
                     tuple(q_values), int(st.session_state["top_k"]))


def selection() -> Selection:
    return st.session_state["_selection"]


# -- the loaded context every analysis page needs ------------------------------------------------
@dataclass
class Context:
    selection: Selection
    choice: metric_choice.MetricChoice
    spec: object
    agent: object
    dataset: object
    agent_key: str
    dataset_key: str
    scorer: object  # xrl_core.metrics.Scorer
    scores: object  # xrl_core.metrics.DatasetScores
    rows: list[dict]
    pick: dict

    @property
    def choice_json(self) -> str:
        return choice_to_json(self.choice)

    @property
    def q_params_json(self) -> str:
        return json.dumps(self.choice.q_params_dict, sort_keys=True)

    def score_of(self, episode_id: int):
        """The per-step scores (xrl_core.metrics.TrajectoryScore) of one episode."""
        return self.scores.by_id(int(episode_id))

    def trajectory(self, episode_id: int):
        return self.dataset.by_id(int(episode_id))


def own_data(env_id: str) -> dict | None:
    return st.session_state.get("own_data", {}).get(env_id)


def set_own_data(env_id: str, agent_path: str, dataset_path: str, label: str) -> None:
    own = dict(st.session_state.get("own_data", {}))
    own[env_id] = {"agent_path": agent_path, "dataset_path": dataset_path, "label": label}
    st.session_state["own_data"] = own


def resolve_paths(sel: Selection) -> tuple[str, str]:
    from xrl_core.assets import bundled

    if sel.source == "own":
        own = own_data(sel.env_id)
        if own is None:
            raise DatasetError(f"you have no dataset of your own for {sel.env_id} yet")
        return own["agent_path"], own["dataset_path"]
    assets = bundled(sel.env_id)
    return str(assets.agent), str(assets.dataset(sel.source))


def _require_own_data(sel: Selection) -> None:
    if sel.source == "own" and own_data(sel.env_id) is None:
        show_error(DatasetError(f"you have no dataset of your own for {sel.env_id} yet"),
                   "Upload an agent and collect a dataset (or upload one) on the Bring your own page.")
        st.page_link(PAGES["byo"], label="Go to Bring your own", icon=":material/upload:")
        st.stop()


def _inputs(sel: Selection):
    """The validated choice, the file paths and what keys them (agent file hash, dataset content)."""
    choice = sel.choice()
    agent_path, dataset_path = resolve_paths(sel)
    try:
        agent_sha, dataset_sha = file_sha256(agent_path), file_sha256(dataset_path)
    except OSError as exc:  # an upload folder removed under a long-idle session, say
        raise DatasetError(f"{exc.filename or 'a file'} is gone ({exc.strerror}); upload it again") from None
    dataset = cached_dataset(dataset_path, sel.env_id, dataset_sha)
    return choice, agent_path, agent_sha, dataset, f"{dataset_path}:{dataset.content_key()}"


def load_context() -> Context:
    """Agent, dataset and scores for the sidebar selection; a user error is shown and stops the page."""
    sel = selection()
    _require_own_data(sel)
    with user_errors():
        choice, agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
        agent = cached_agent(agent_path, sel.env_id, agent_sha, agent_trusted(agent_sha))
        scorer = cached_scorer(agent, dataset, agent_sha, dataset_key, choice.q_estimator,
                               json.dumps(choice.q_params_dict, sort_keys=True))
        scores = cached_scores(scorer, agent_sha, dataset_key, choice_to_json(choice))
        rows = ui_records.ranking_records(dataset, scores)
        pick = ui_records.pick_record(rows, sel.top_k)
    return Context(sel, choice, agent.spec, agent, dataset, agent_sha, dataset_key, scorer, scores, rows, pick)


@dataclass
class RankingView:
    """What the Overview and the ranking need: no agent, when the ranking was computed before."""

    selection: Selection
    choice: metric_choice.MetricChoice
    spec: object
    dataset: object
    rows: list[dict]
    pick: dict
    record: dict


@st.cache_data(show_spinner=False, max_entries=16)
def _stored_ranking(key: str) -> dict | None:
    return ranking_store.stored_ranking(key)


def load_ranking() -> RankingView:
    """The ranking of the sidebar selection, from the disk cache when it was computed before.

    A stored ranking needs neither torch nor the agent, so the first page is quick on a relaunch; a
    page then calls :func:`warm_up` at its end to load the agent in the background for the next page.
    """
    sel = selection()
    _require_own_data(sel)
    with user_errors():
        choice, agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
        key = ranking_store.ranking_cache_key(agent_sha, dataset.content_key(), choice)
        stored = _stored_ranking(key)
        if stored is None or not stored.get("rows"):
            ctx = load_context()
            stored = ranking_store.cached_ranking(key, lambda: {"rows": ctx.rows, "record": ctx.scores.record})
            _stored_ranking.clear()
        rows = stored["rows"]
        pick = ui_records.pick_record(rows, sel.top_k)
    return RankingView(sel, choice, get_env_spec(sel.env_id), dataset, rows, pick, stored.get("record", {}))


_WARMED: set = set()


def warm_up(sel: Selection) -> None:
    """Load the agent and fit the scorer in a background thread (once per selection and process)."""
    import threading

    key = (sel.env_id, sel.source, sel.q_estimator, sel.q_values)
    if key in _WARMED:
        return
    _WARMED.add(key)
    trusted = set(st.session_state.get("_trusted_agents", set()))  # the thread has no session state

    def work() -> None:
        try:
            choice, agent_path, agent_sha, dataset, dataset_key = _inputs(sel)
            agent = cached_agent(agent_path, sel.env_id, agent_sha, agent_sha in trusted)
            cached_scorer(agent, dataset, agent_sha, dataset_key, choice.q_estimator,
                          json.dumps(choice.q_params_dict, sort_keys=True))
        except Exception:  # the page that needs it will load it again and show the error there
            _WARMED.discard(key)

    threading.Thread(target=work, name="xrl-warm-up", daemon=True).start()


# -- the trajectory the pages talk about -----------------------------------------------------------
def chosen_episode(ctx: Context) -> int:
    """The episode the user last picked (on any page), else the paper's pick."""
    ids = {r["episode_id"] for r in ctx.rows}
    ep = st.session_state.get("chosen_episode")
    return int(ep) if ep in ids else int(ctx.pick["episode_id"])


def set_chosen_episode(episode_id: int, keep_step: bool = False) -> None:
    """The episode every page shows; another episode forgets the chosen step (unless it came with it)."""
    if st.session_state.get("chosen_episode") != int(episode_id) and not keep_step:
        st.session_state.pop("chosen_step", None)
    st.session_state["chosen_episode"] = int(episode_id)
    _write_url("episode", int(episode_id))
    _write_url("step", st.session_state.get("chosen_step"))


def chosen_step(length: int) -> int | None:
    """The step the user last chose (on One trajectory, Counterfactuals or in a link), if within 0..length."""
    t = st.session_state.get("chosen_step")
    return int(t) if t is not None and 0 <= int(t) <= length else None


def set_chosen_step(step: int | None) -> None:
    st.session_state["chosen_step"] = None if step is None else int(step)
    _write_url("step", st.session_state["chosen_step"])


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
            show_error(TrajectoryNotFoundError(f"episode {wanted!r} is not a number"))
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


UPLOAD_DIR_PREFIX = "xrl-dashboard-"
STALE_UPLOAD_DIR_S = 24 * 3600  # without a Streamlit runtime to ask, a folder this old is an orphan
_OWN_DIRS: list[str] = []


def _session_id() -> str | None:
    from streamlit.runtime.scriptrunner import get_script_run_ctx

    ctx = get_script_run_ctx(suppress_warning=True)
    return getattr(ctx, "session_id", None)


def remove_ended_session_dirs(root: str | None = None) -> list[str]:
    """Remove the upload folders of browser sessions that have ended (or, failing that, gone stale).

    Streamlit has no hook for the end of a session, so every new session folder sweeps the others:
    one whose session the runtime no longer knows is removed, and so is one older than a day when
    no runtime is there to ask. The folders of this process go when it exits.
    """
    import shutil
    import time

    from streamlit import runtime

    root = Path(root or tempfile.gettempdir())
    active = runtime.get_instance().is_active_session if runtime.exists() else None
    removed = []
    for d in root.glob(f"{UPLOAD_DIR_PREFIX}*"):
        try:
            if not d.is_dir():
                continue
            sid = (d / ".session").read_text().strip() if (d / ".session").exists() else ""
            if sid and sid == _session_id():
                continue
            ended = (active is not None and sid and not active(sid)) or time.time() - d.stat().st_mtime > STALE_UPLOAD_DIR_S
            if ended:
                shutil.rmtree(d, ignore_errors=True)
                removed.append(str(d))
        except OSError:
            continue
    return removed


def _remove_own_dirs() -> None:
    import shutil

    for d in _OWN_DIRS:
        shutil.rmtree(d, ignore_errors=True)


def session_dir() -> Path:
    """A private temp folder per browser session for uploads and collected datasets.

    Removed by :func:`remove_ended_session_dirs` once the session has ended, and at exit.
    """
    d = st.session_state.get("_session_dir")
    if d is None or not Path(d).is_dir():
        import atexit

        remove_ended_session_dirs()
        d = tempfile.mkdtemp(prefix=UPLOAD_DIR_PREFIX)
        (Path(d) / ".session").write_text(_session_id() or "")
        if not _OWN_DIRS:
            atexit.register(_remove_own_dirs)
        _OWN_DIRS.append(d)
        st.session_state["_session_dir"] = d
    return Path(d)
