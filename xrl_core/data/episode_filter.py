"""Episode filters: rank or tabulate a subset of a dataset (``--filter policy=stochastic``).

Each filter is declared as data (:class:`~xrl_core.foundations.params.ParamSpec`), so the CLI help
lists them with no per-filter code. Several filters combine with AND. The filtered episodes form
a dataset of their own: the Q-estimator is fitted on them, and chance, oracle and the dataset-level
constants are theirs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

from xrl_core.data.trajectory import FROZEN_POLICY
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import DatasetError
from xrl_core.foundations.params import ParamSpec, parse_assignments, resolve_params

FILTERS: tuple[ParamSpec, ...] = (
    ParamSpec("policy", "choice", None, choices=("stochastic", "deterministic", "unknown"),
              help="how the actions were chosen: sampled (training rollouts) or the policy's mode"),
    ParamSpec("source", "choice", None, choices=("training", "frozen"),
              help="recorded during training, or by the frozen final policy"),
    ParamSpec("success", "choice", None, choices=("yes", "no"), help="whether the episode succeeded"),
    ParamSpec("min_timestep", "int", None, min=0, help="training timestep at which the episode began, at least"),
    ParamSpec("max_timestep", "int", None, min=0, help="training timestep at which the episode began, at most"),
)
FILTER_HELP = "; ".join(f"{p.name}=" + ("|".join(p.choices) if p.choices else "N") for p in FILTERS)


def parse_filters(items: Sequence[str] | None) -> dict:
    """``["policy=stochastic"]`` as checked values; unknown names list the valid ones."""
    given = parse_assignments(items, "--filter")
    if not given:
        return {}
    resolved = resolve_params(FILTERS, given, "--filter")
    return {name: value for name, value in resolved.items() if name in given}


def _keeps(traj, spec, filters: Mapping) -> bool:
    for name, value in filters.items():
        if name == "policy" and traj.policy != value:
            return False
        if name == "source" and (traj.collected_at_timestep == FROZEN_POLICY) != (value == "frozen"):
            return False
        if name == "success" and spec.is_success(traj.episode_return, traj.terminated) != (value == "yes"):
            return False
        if name == "min_timestep" and not (traj.collected_at_timestep != FROZEN_POLICY and traj.collected_at_timestep >= value):
            return False
        if name == "max_timestep" and not (traj.collected_at_timestep != FROZEN_POLICY and traj.collected_at_timestep <= value):
            return False
    return True


def describe(filters: Mapping) -> str:
    return ", ".join(f"{k}={v}" for k, v in filters.items())


def _what_there_is(dataset, spec, filters: Mapping) -> str:
    """What the dataset holds for each filter given, so an empty selection says which value would keep some."""
    trajs = dataset.trajectories
    timesteps = [t.collected_at_timestep for t in trajs if t.collected_at_timestep != FROZEN_POLICY]
    facts = {
        "policy": f"their policy values: {', '.join(sorted({t.policy for t in trajs}))}",
        "source": f"{len(timesteps)} recorded during training, {len(trajs) - len(timesteps)} by the final agent",
        "success": f"{sum(spec.is_success(t.episode_return, t.terminated) for t in trajs)} succeeded",
        "timestep": (f"the training episodes began at timesteps {min(timesteps)}..{max(timesteps)}" if timesteps
                     else "none was recorded during training"),
    }
    names = dict.fromkeys("timestep" if name.endswith("_timestep") else name for name in filters)
    return "; ".join(facts[name] for name in names)


def filter_dataset(dataset, filters: Mapping):
    """The dataset's episodes that pass every filter, as a dataset (the same object when there are none)."""
    if not filters:
        return dataset

    spec = get_env_spec(dataset.env_id)
    kept = [t for t in dataset.trajectories if _keeps(t, spec, filters)]
    if not kept:
        raise DatasetError(f"the filter {describe(filters)} leaves none of the {len(dataset)} episodes"
                           f" ({_what_there_is(dataset, spec, filters)}); loosen or drop --filter")
    # Every other field (metadata, the checkpoints file the episodes name) stays, so explain works on the subset.
    return dataclasses.replace(dataset, trajectories=kept, extra={**dataset.extra, "filter": dict(filters)},
                               metadata=dict(dataset.metadata))
