"""Both engines play exactly the branches the engine wing played before it became ``xrl_core.engines``.

The hashes below were recorded from the base commit 47803f5 (``xrl_core/rollouts.py``,
``rollout_server.py``, ``greedy_net.py``), on this machine, by ``python tests/test_engine_hashes.py``
run with that commit first on ``PYTHONPATH``. Per bundled env, one frozen-dataset episode (the median
by length), a dozen branches (held actions, a horizon, a raw forced action for continuous actions), on
each engine, greedy and sampled continuations; per case a sha256 over every branch's returns, actions,
observations and end flags. Continuous actions carry float32 rounding into the physics, so their case is
checked only where the kernel fingerprint (``tests/test_pinned_branches.py``) is the one recorded here.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

RECORDED_KERNELS = "09dc291ab7cdbe98"
RECORDED = {
    "Acrobot-v1 inline False": "6a8d583bbd21bd8e",
    "Acrobot-v1 inline True": "3c23cb3d3ce03a2a",
    "Acrobot-v1 tree False": "6a8d583bbd21bd8e",
    "Acrobot-v1 tree True": "3c23cb3d3ce03a2a",
    "LunarLander-v3 inline False": "accad933186e5244",
    "LunarLander-v3 inline True": "edcfc7968ecd3146",
    "LunarLander-v3 tree False": "accad933186e5244",
    "LunarLander-v3 tree True": "edcfc7968ecd3146",
    "LunarLanderContinuous-v3 inline False": "4e17f89806a53a8f",
    "LunarLanderContinuous-v3 inline True": "d8850bb5989efa90",
    "LunarLanderContinuous-v3 tree False": "4e17f89806a53a8f",
    "LunarLanderContinuous-v3 tree True": "d8850bb5989efa90",
}


def _engines():
    try:
        from xrl_core.engines.spec import BranchSpec
        from xrl_core.engines.jobs import run_branches
    except ImportError:  # the base commit
        from xrl_core.rollouts import BranchSpec, run_branches
    return BranchSpec, run_branches


def episode(env_id: str):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled(env_id)
    trajs = sorted(load_dataset(b.dataset("frozen"), env_id=env_id).trajectories, key=lambda t: t.length)
    return load_agent(b.agent, env_id), trajs[len(trajs) // 2]


def branch_specs(agent, traj) -> list:
    BranchSpec, _ = _engines()
    T = traj.length
    steps = sorted({0, 1, T // 5, T // 3, T // 2, (2 * T) // 3, T - 40, T - 3, T - 1})
    specs = [BranchSpec.hold(s, (i % 2), hold=1 + i % 3) for i, s in enumerate(steps)]
    specs.append(BranchSpec.hold(T // 2, 1, hold=2, stop=T // 2 + 25))  # a horizon
    if agent.spec.is_continuous:
        specs.append(BranchSpec.hold_raw(T // 3, traj.actions[T // 3], hold=3))
    return specs


def case_hash(env_id: str, engine: str, stochastic: bool) -> str:
    _, run_branches = _engines()
    agent, traj = episode(env_id)
    out = run_branches(agent, traj, branch_specs(agent, traj), stochastic=stochastic, seed=7, workers=1,
                       engine=engine)
    h = hashlib.sha256()
    for r in out:
        h.update(np.ascontiguousarray(r.rewards, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(r.actions).tobytes())
        h.update(np.ascontiguousarray(r.observations, dtype=np.float32).tobytes())
        h.update(bytes([r.terminated, r.truncated]))
    return h.hexdigest()[:16]


CASES = [(env, engine, stochastic) for env in ("Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3")
         for engine in ("inline", "tree") for stochastic in (False, True)]


@pytest.mark.parametrize("env_id,engine,stochastic", CASES)
def test_branches_hash_as_the_base_commit_played_them(env_id, engine, stochastic, monkeypatch):
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    if env_id.endswith("Continuous-v3"):
        from tests.test_pinned_branches import kernel_fingerprint

        if kernel_fingerprint(env_id) != RECORDED_KERNELS:
            pytest.skip(f"continuous hashes were recorded on float32 kernels {RECORDED_KERNELS}")
    assert case_hash(env_id, engine, stochastic) == RECORDED[f"{env_id} {engine} {stochastic}"]


if __name__ == "__main__":
    for env, engine, stochastic in CASES:
        print(f'    "{env} {engine} {stochastic}": "{case_hash(env, engine, stochastic)}",', flush=True)
