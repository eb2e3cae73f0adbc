"""Cached loaders shared by every page.

Agents, fitted scorers, datasets and scores are cached with ``st.cache_resource`` (loaded once, never
mutated: ``st.cache_data`` would unpickle a copy of a large dataset on every call); comparisons and
small values with ``st.cache_data``, keyed by the widget values passed in as arguments.
Objects that cannot be hashed (the agent, the dataset) go in as ``_``-prefixed arguments next to a
content key that stands for them.
"""

from __future__ import annotations

import json

import streamlit as st

from xrl_core.agents.agent import algorithm_of, load_agent
from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.data.dataset import load_dataset, read_episode_facts
from xrl_core.explain import episode_store, metric_choice, metric_comparison, ranking_store
from xrl_core.explain.ranking_store import dataset_content_key
from xrl_core.foundations.io import content_sha256


@st.cache_resource(show_spinner="Loading the agent…", max_entries=8)
def cached_agent(path: str, env_id: str, sha256: str, trust: bool = False):
    """``sha256`` keys the cache by file content, so a re-uploaded file with the same name reloads.

    Without ``trust`` the restricted loader reads the file (nothing in it runs)."""
    return load_agent(path, env_id, trust=trust)


# Datasets and scores are resources, not data: st.cache_data unpickles a fresh copy on every call,
# which for a 1M-step dataset cost most of each rerun (docs/SCALING.md). No page mutates them.
@st.cache_resource(show_spinner="Reading the dataset…", max_entries=8)
def cached_dataset(path: str, env_id: str, sha256: str):
    """``sha256`` (of the file's bytes) keys the cache: a file rewritten in place is read again."""
    return load_dataset(path, env_id)


@st.cache_resource(show_spinner=False, max_entries=16)
def cached_facts(path: str, env_id: str, sha256: str):
    """The per-episode scalars of a dataset file (xrl_core.data.dataset.EpisodeFacts): milliseconds, no steps decoded."""
    return read_episode_facts(path, env_id)


@st.cache_data(show_spinner=False, max_entries=16)
def cached_content_key(path: str, env_id: str, sha256: str) -> str:
    """The dataset's content key; remembered on disk by the file's sha256 (ranking_store.dataset_content_key),
    so the first page of a relaunched app does not decode the dataset to find its stored ranking."""
    return dataset_content_key(path, env_id, sha256, lambda: cached_dataset(path, env_id, sha256))


@st.cache_resource(show_spinner="Fitting the Q-estimator…", max_entries=8)
def cached_scorer(_agent, _dataset, agent_key: str, dataset_key: str, q_estimator: str, q_params_json: str):
    """The fitted Q-estimator for the dataset; shared by every metric, so changing the metric does not refit."""
    choice = metric_choice.MetricChoice.make(q_estimator=q_estimator, q_params=json.loads(q_params_json))
    scorer = metric_choice.make_scorer(_agent, _dataset, choice)
    if _dataset.trajectories:
        scorer.inputs(_dataset.trajectories[0])  # fill its per-trajectory arrays now, before sessions share it
    return scorer


@st.cache_resource(show_spinner="Scoring every trajectory…", max_entries=16)
def cached_scores(_scorer, agent_key: str, dataset_key: str, choice_json: str):
    return metric_choice.score_choice(_scorer, choice_from_json(choice_json))


@st.cache_data(show_spinner="Scoring the dataset with every metric…", max_entries=8)
def cached_comparison(_scorer, agent_key: str, dataset_key: str, q_estimator: str, q_params_json: str,
                      top_k: int, aggregate: str):
    return metric_comparison.compare_metrics(_scorer, top_k, aggregate)


@st.cache_resource(show_spinner=False, max_entries=8)
def cached_policy_source(_agent, _dataset, agent_key: str, dataset_key: str, checkpoints_key: str, choice: str):
    """Who plays the branches (xrl_core.counterfactuals.policies), checked against the dataset once per choice."""
    return resolve_policy_source(_agent, _dataset, choice)


def file_sha256(path: str) -> str:
    """A file's identity is its content: hashed on every run (milliseconds for the bundled files), never
    path + mtime + size, which a rewritten file can keep. A folder (an RL Zoo run) is hashed file by file."""
    return content_sha256(path)


def choice_to_json(choice: metric_choice.MetricChoice) -> str:
    return json.dumps(choice.to_dict(), sort_keys=True)


def choice_from_json(text: str) -> metric_choice.MetricChoice:
    return metric_choice.MetricChoice.from_dict(json.loads(text))


@st.cache_data(show_spinner=False, max_entries=16)
def _agent_algorithm(path: str, sha256: str, env_id: str) -> str:
    """PPO, A2C, DQN, SAC or TD3, of a model zip or an RL Zoo run folder (nothing unpickled, no torch)."""
    return algorithm_of(path, env_id)


@st.cache_data(show_spinner=False, max_entries=16)
def _stored_ranking(key: str) -> dict | None:
    return ranking_store.stored_ranking(key)


@st.cache_data(show_spinner=False, max_entries=16)
def _stored_episode_inputs(key: str) -> dict | None:
    """The stored Q, V and pi of a dataset's top-ranked episodes (xrl_core.explain.episode_store), or None."""
    return episode_store.stored_episode_inputs(key)
