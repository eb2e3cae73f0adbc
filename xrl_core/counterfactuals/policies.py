"""Which policy plays the counterfactual branches: the one that acted, the final agent, or another file.

A counterfactual asks "had *this* agent acted otherwise here, would it have done better?". For an
episode recorded during training, *this* agent is the checkpoint that played it (``episode``);
the loaded, final agent (``final``) answers another question: how much has it improved since.
A third choice is any other agent file (``ZIP``).

``resolve_policy_source(agent, dataset, choice)`` checks the choice against the dataset once
(checkpoint file present, of the same run, naming every checkpoint the episodes need) and
returns a :class:`PolicySource`; ``source.for_trajectory(traj)`` gives the :class:`BranchPolicies`
the rollout engine asks for the policy of a branch that starts at step t.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field
from pathlib import Path

from xrl_core.agents.agent import Agent, load_agent
from xrl_core.agents.checkpoints import CheckpointError, CheckpointStore, check_policy, open_checkpoints
from xrl_core.data.dataset import Dataset
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.lazy import lazy_import

POLICY_CHOICES = ("episode", "final")
POLICY_HELP = ("who plays the branches: episode (the training checkpoint that played the episode; the default"
               " where the dataset has checkpoints), final (the loaded agent; the default otherwise) or the path"
               " of another agent .zip")


def checkpoint_agent(agent: Agent, store: CheckpointStore, ckpt_id: int) -> Agent:
    """``agent`` with the acting weights of checkpoint ``ckpt_id`` (its critic stays the loaded agent's)."""
    torch = lazy_import("torch")

    state = store.state(ckpt_id)
    # every acting parameter, each of its shape: a missing one would leave the loaded agent's weight in place
    check_policy(store, agent.model.policy, f"the agent {_agent_name(agent)}")
    policy = copy.deepcopy(agent.model.policy)
    try:
        result = policy.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()}, strict=False)
    except RuntimeError:
        raise CheckpointError(f"{store.path}: checkpoint {ckpt_id}'s network does not match the agent's; pass the"
                              " agent of the run that wrote the checkpoints (--agent)") from None
    if result.unexpected_keys:
        raise CheckpointError(f"{store.path}: checkpoint {ckpt_id} has parameters the agent lacks"
                              f" ({', '.join(result.unexpected_keys[:3])}); pass the run's own agent (--agent)")
    model = copy.copy(agent.model)  # shares the spaces; only the acting weights differ
    model.policy = policy
    return Agent(model=model, spec=agent.spec, algorithm=agent.algorithm, path=store.path,
                 sha256=store.sha256(ckpt_id), normalizer=agent.normalizer)


@dataclass
class BranchPolicies:
    """The policies of one trajectory's branches, by branch step."""

    source: PolicySource
    traj: Trajectory

    def for_step(self, t: int) -> Agent:
        return self.source.agent_for(self.traj, t)

    def key(self, t: int) -> str:
        """What identifies the acting weights, for cache keys."""
        return str(self.for_step(t).sha256)

    def describe(self, steps=None) -> str:
        return self.source.describe(self.traj, steps)


@dataclass
class PolicySource:
    """The resolved ``--policy`` choice for a dataset."""

    kind: str  # "episode", "final" or "file"
    agent: Agent  # the loaded agent: "final", and the base the checkpoints' weights go into
    dataset_agent_sha256: str | None = None
    store: CheckpointStore | None = None
    other: Agent | None = None  # kind "file"
    _loaded: dict[int, Agent] = field(default_factory=dict, repr=False)

    def for_trajectory(self, traj: Trajectory) -> BranchPolicies:
        self.check(traj)
        return BranchPolicies(self, traj)

    def check(self, traj: Trajectory) -> None:
        """Refuse, before any work, a trajectory this source cannot name the acting policy of."""
        if self.kind != "episode" or traj.checkpoint_ids:
            if self.kind == "episode" and self.store is not None:
                missing = [i for i in traj.checkpoint_ids if i not in self.store.ids]
                if missing:
                    raise CheckpointError(
                        f"{self.store.path} lacks checkpoint {missing[0]} that played episode {traj.episode_id};"
                        " it belongs to another run: pass the run's own checkpoints.npz (--checkpoints FILE)")
            return
        if not self._played_by_loaded_agent(traj):
            raise CheckpointError(
                f"episode {traj.episode_id} names no checkpoint (a dataset of schema 1, or collected without"
                " checkpoints), so the policy that played it is unknown; use --policy final, or record the data"
                " with `xrl train`, which saves checkpoints")

    def _played_by_loaded_agent(self, traj: Trajectory) -> bool:
        return traj.collected_at_timestep == FROZEN_POLICY and not self.recorded_by_another_agent()

    def recorded_by_another_agent(self) -> bool:
        """The dataset names the agent that recorded it, and that is not the loaded one."""
        return self.dataset_agent_sha256 not in (None, self.agent.sha256)

    def agent_for(self, traj: Trajectory, t: int) -> Agent:
        if self.kind == "final":
            return self.agent
        if self.kind == "file":
            return self.other
        ckpt = traj.checkpoint_at(t)
        if ckpt is None:
            self.check(traj)
            return self.agent
        if ckpt not in self._loaded:
            self._loaded[ckpt] = checkpoint_agent(self.agent, self.store, ckpt)
        return self._loaded[ckpt]

    def describe(self, traj: Trajectory, steps=None) -> str:
        """A plain sentence naming who plays the branches of ``traj`` (from ``steps``; default: all)."""
        played_in_training = traj.collected_at_timestep != FROZEN_POLICY
        if self.kind == "file":
            return f"Branches are played by another agent, {self.other.path.name}."
        if self.kind == "final":
            if played_in_training:
                return (f"Branches are played by the final agent, while this episode was played at training step"
                        f" {traj.collected_at_timestep:,}: 'better' also measures how much the agent improved since.")
            if self.recorded_by_another_agent():
                return (f"Branches are played by the loaded agent, {_agent_name(self.agent)}, while this episode was"
                        f" recorded by another agent (sha256 {str(self.dataset_agent_sha256)[:12]}): 'better' also"
                        " measures how the two agents differ.")
            return "Branches are played by the final agent, which also played this episode."
        steps = range(traj.length) if steps is None else steps
        ckpts = sorted({c for t in steps if (c := traj.checkpoint_at(t)) is not None})
        if not ckpts:
            return "Branches are played by the final agent, which also played this episode."
        if len(ckpts) == 1:
            return (f"Branches are played by the policy that played this episode: its training checkpoint"
                    f" {ckpts[0]} (weights at training step {self.store.timestep(ckpts[0]):,}).")
        named = " and ".join(f"{c} (training step {self.store.timestep(c):,})" for c in ckpts)
        return ("Branches are played by the policies that played this episode: from each branch step, the"
                f" checkpoint that chose the action there (checkpoints {named}).")

    def summary(self) -> dict:
        return {"policy": self.kind, "checkpoints": str(self.store.path) if self.store else None,
                "agent": str(self.other.path if self.other else self.agent.path)}


def parse_policy_choice(text: str | None) -> str | None:
    if text is None:
        return None
    text = str(text).strip()
    if not text:
        raise InvalidParameterError("--policy is empty; use episode, final or the path of an agent .zip")
    return text


def resolve_policy_source(agent: Agent, dataset: Dataset, choice: str | None = None,
                          checkpoints: str | os.PathLike | None = None, trust: bool = False) -> PolicySource:
    """Check ``choice`` (None: ``episode`` where the dataset has checkpoints, else ``final``) against ``dataset``."""
    choice = parse_policy_choice(choice)
    if choice is None:
        choice = "episode" if (dataset.has_checkpoints or checkpoints) else "final"
    if choice == "final":
        return PolicySource("final", agent, dataset.agent_sha256)
    if choice == "episode":
        store = None
        if dataset.has_checkpoints or checkpoints:
            store = _open_store(dataset, checkpoints)
            check_policy(store, agent.model.policy, f"the agent {_agent_name(agent)}")
        source = PolicySource("episode", agent, dataset.agent_sha256, store=store)
        if store is None and source.recorded_by_another_agent():
            raise CheckpointError(
                f"{_name(dataset)} was recorded by another agent (sha256 {str(dataset.agent_sha256)[:12]}) than the"
                f" loaded one ({_agent_name(agent)}, sha256 {str(agent.sha256)[:12]}), so --policy episode cannot play"
                " its episodes' policy; pass the agent that recorded it with --agent, or branch with --policy final")
        if store is None and not all(source._played_by_loaded_agent(t) for t in dataset.trajectories):
            raise CheckpointError(
                f"{_name(dataset)} has no checkpoints (schema {dataset.metadata.get('schema_version', '?')}), so the"
                " policy that played its training episodes is unknown; branch with --policy final, or record the"
                " data with `xrl train`, which saves checkpoints")
        return source
    path = Path(choice)
    if path.suffix != ".zip" and choice.lower() not in ("episode", "final"):
        if not path.exists():
            raise InvalidParameterError(f"--policy {choice!r}: use episode, final or the path of an agent .zip")

    other = load_agent(path, agent.env_id, **({"trust": True} if trust else {}))
    return PolicySource("file", agent, dataset.agent_sha256, other=other)


def _agent_name(agent: Agent) -> str:
    return agent.path.name if agent.path is not None else "an agent made in memory"


def _name(dataset: Dataset) -> str:
    return str(dataset.path) if dataset.path else "this dataset"


def dataset_checkpoints(dataset: Dataset, checkpoints: str | os.PathLike | None = None) -> CheckpointStore:
    """The checkpoint store of a dataset, checked against its episodes (not against an agent: that is
    :func:`resolve_policy_source`, before a checkpoint plays), e.g. to list its checkpoints without loading one."""
    return _open_store(dataset, checkpoints)


def _open_store(dataset: Dataset, checkpoints) -> CheckpointStore:
    run_id = (dataset.checkpoints or {}).get("run_id")
    if checkpoints:
        path = Path(checkpoints)
    else:
        if dataset.path is None:
            raise CheckpointError("this dataset was not read from a file, so its checkpoints cannot be found;"
                                  " pass --checkpoints FILE")
        path = dataset.path.parent / dataset.checkpoints["file"]
        if not path.exists():
            raise CheckpointError(
                f"{dataset.path} names its checkpoints {dataset.checkpoints['file']}, which is missing beside it;"
                " copy it from the training run, pass --checkpoints FILE, or branch with --policy final")
    store = open_checkpoints(path, env_id=dataset.env_id, run_id=run_id)
    needed = sorted({i for t in dataset.trajectories for i in t.checkpoint_ids} - set(store.ids))
    if needed:
        raise CheckpointError(f"{path} lacks checkpoint {needed[0]} (and {len(needed) - 1} more) that the dataset's"
                              " episodes name; pass the run's own checkpoints.npz (--checkpoints FILE)")
    return store
