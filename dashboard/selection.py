"""The shared selection: the sidebar's widgets, its mirror in the URL, and the episode and step the pages talk about."""

from __future__ import annotations

from dataclasses import dataclass

import streamlit as st

from dashboard import glossary
from dashboard.loaders import _agent_algorithm, cached_facts, file_sha256
from dashboard.session import own_data
from xrl_core import metrics
from xrl_core.data import assets
from xrl_core.data.assets import bundled
from xrl_core.envs.spec import ENVS, get_env_spec
from xrl_core.explain import metric_choice
from xrl_core.foundations.errors import DatasetError, XRLError

DEFAULT_ENV = "LunarLander-v3"


SOURCES = ("training", "frozen", "own")


SOURCE_LABELS = {
    "training": "Bundled: recorded during training",
    "frozen": "Bundled: the final agent (frozen)",
    "own": "Your own (from Bring your own)",
}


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


def resolve_paths(sel: Selection) -> tuple[str, str]:
    """The agent and dataset files of a selection: the bundled ones, or this session's own."""
    if sel.source == "own":
        own = own_data(sel.env_id)
        if own is None:
            raise DatasetError(f"you have no dataset of your own for {sel.env_id} yet")
        return own["agent_path"], own["dataset_path"]
    assets = bundled(sel.env_id)
    return str(assets.agent), str(assets.dataset(sel.source))


def _clean(values: tuple) -> dict:
    # Empty text boxes mean "derived from the data" (None) for optional parameters.
    return {k: (None if isinstance(v, str) and not v.strip() else v) for k, v in values}


def _float_step(default) -> float:
    x = abs(float(default)) if default else 1.0
    return float(f"{x / 10:.1g}") if x < 1 else 0.1 if x < 10 else 1.0


def param_widget(spec: dict, key: str, where) -> object:
    """One widget drawn from a parameter declaration (xrl_core.foundations.params.ParamSpec.to_dict())."""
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


# Every view is a deep link: ``/<page>?env=..&dataset=..&metric=..&episode=..&step=..``. The session
# holds the selection; the URL mirrors it. A value in the URL that differs from what this session
# last wrote there came from outside (an opened link, an edited address) and is applied once.
URL_WIDGETS = {"env": "env", "dataset": "dataset_source", "metric": "metric"}


URL_PARAMS = ("env", "dataset", "metric", "episode", "step")


def quoted(value) -> str:
    """A value from the URL as an error line quotes it: cut to 40 characters, one line (a link can hold
    10,000 characters or a newline)."""
    text = repr(str(value))
    return text if len(text) <= 40 else text[:37] + "..."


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
                problems.append(f"The link's {param} {quoted(value)} is not one of {', '.join(options[param])};"
                                " the sidebar keeps its choice.")
        elif param == "episode":
            st.session_state["_url_episode"] = value
            st.session_state.pop("chosen_step", None)
        else:
            try:
                st.session_state["chosen_step"] = int(value)
            except ValueError:
                problems.append(f"The link's step {quoted(value)} is not a number.")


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


# Page widgets whose value the user sets and expects to find again after visiting another page. Streamlit
# drops the state of every widget a run does not draw, so the next visit showed the defaults again (One
# trajectory's 8 marked states back to 5, the Counterfactuals options, the branch policy, the test settings).
# Not kept: uploads and buttons (their state cannot be written), "I trust this file" (an opt-in for one
# upload), widgets whose options change with the data (the metrics multiselect, episode and step pickers,
# which the shared selection keeps).
KEPT_WIDGETS = (
    "traj_critical_m", "ranking_top_only", "branch_policy",
    "cf_scope", "cf_top_m", "cf_hold", "cf_continuation", "cf_samples", "cf_seed", "cf_equal_tol", "cf_equal_rtol",
    "fid_episodes", "fid_frac", "fid_seed", "overview_draws", "overview_seed", "compare_draws", "compare_seed",
    "byo_episodes", "byo_seed", "byo_stochastic",
)


def keep_page_widgets() -> None:
    """Write each kept widget's value back, so it outlives runs of pages that do not draw it."""
    for key in KEPT_WIDGETS:
        if key in st.session_state:
            st.session_state[key] = st.session_state[key]


def link_params(**overrides) -> dict[str, str]:
    """The selection as query parameters for a link to another page (``st.page_link(query_params=...)``),
    so the link also works opened in a new tab."""
    params = {k: v for k, v in st.session_state.get("_url_written", {}).items() if v is not None}
    params.update({k: str(v) for k, v in overrides.items() if v is not None})
    return params


def runnable_q_estimators(env_id: str, source: str) -> dict[str, str | None]:
    """Per Q-estimator, why it cannot run on the selection's agent and dataset (None: it can).

    When the files cannot be read, every estimator is offered: the page then shows that error."""
    names = [d["name"] for d in metric_choice.q_estimator_declarations()]
    try:
        sel = Selection(env_id, source, metrics.DEFAULT_METRIC, (), metric_choice.DEFAULT_Q_ESTIMATOR, (), 1)
        agent_path, dataset_path = resolve_paths(sel)
        algorithm = _agent_algorithm(agent_path, file_sha256(agent_path), env_id)
        facts = cached_facts(dataset_path, env_id, file_sha256(dataset_path))
    except (XRLError, OSError):
        return {name: None for name in names}
    return metric_choice.runnable_q_estimators(algorithm, facts.total_steps, len(facts.unreplayable_ids))


def _forget_episode() -> None:
    """Another env or dataset: its episode ids are others, so the episode and step chosen go."""
    for key in ("chosen_episode", "chosen_step", "_url_episode"):
        st.session_state.pop(key, None)
    for param in ("episode", "step"):
        _write_url(param, None)


def _env_changed() -> None:
    """Another env: its episodes are others, and "your own" data, if the last env had it, is not this
    one's: left selected, every page said "you have no dataset of your own" instead of showing the bundled."""
    _forget_episode()
    env_id = st.session_state.get("env")
    if st.session_state.get("dataset_source") == "own" and own_data(env_id) is None and has_bundled(env_id):
        st.session_state["dataset_source"] = SOURCES[0]


def has_bundled(env_id: str) -> bool:
    """xrl's own envs come with a bundled agent and datasets; one a plugin registers, or one chosen on
    Bring your own, does not."""
    return assets.has_bundled(env_id)


def sidebar() -> Selection:
    """Draw the shared selection in the sidebar and return it (called by app.py on every run)."""
    sb = st.sidebar
    # The bundled envs, then any env this session brought its own data for (Bring your own).
    bundled = [e for e in ENVS.names() if has_bundled(e)]
    envs = bundled + [e for e in st.session_state.get("own_data", {}) if e not in bundled]
    decls = {d["name"]: d for d in metric_choice.metric_declarations()}
    names = list(decls)
    _apply_url({"env": envs, "dataset": list(SOURCES), "metric": names})
    switch_env = st.session_state.pop("switch_to_env", None)
    if switch_env in envs and switch_env != st.session_state.get("env"):
        st.session_state["env"] = switch_env
        _forget_episode()
    if st.session_state.pop("switch_to_own", False):
        st.session_state["dataset_source"] = "own"
    for key, default in (("env", DEFAULT_ENV), ("dataset_source", SOURCES[0]), ("metric", metrics.DEFAULT_METRIC)):
        st.session_state.setdefault(key, default)
    for problem in st.session_state.pop("_url_problems", []):
        sb.warning(problem, icon=":material/link_off:")
    sb.selectbox("Environment", envs, key="env", on_change=_env_changed,
                 help="The Gymnasium environment: the bundled ones (each with an agent and datasets), and any you"
                      " brought your own data for on the Bring your own page.")
    env_id = st.session_state["env"]
    sources = SOURCES if has_bundled(env_id) else ("own",)
    if st.session_state.get("dataset_source") not in sources:
        st.session_state["dataset_source"] = sources[0]
    sb.radio("Dataset", sources, format_func=SOURCE_LABELS.get, key="dataset_source", on_change=_forget_episode,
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
                      " (slow, small datasets only); native: the agent's own Q-network (DQN, SAC, TD3);"
                      " rollout: each action forced, then the policy that acted plays on for its horizon"
                      " (counterfactual; its estimated time is shown before it starts)."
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
