"""The rollout engine's branches are the ones it played when they were pinned here.

Other tests compare the engines, worker counts and batch sizes with each other; this one anchors
them to recorded results, so that a change meant to be faster cannot change what the branches do
without a test saying so. Per bundled env: one frozen-dataset episode (a quarter of the way up by
length), three branch steps, two alternatives each; per branch its length, end flags, return (4
decimals) and a sha256 of its actions (continuous actions rounded to 4 decimals, so the pin holds
wherever float32 rounds alike). Pinned on 2026-12-14 with the code before and after that day's
engine changes (identical). If a change is *meant* to change the branches, rerun
`python tests/test_pinned_branches.py` and paste its output into PINNED, saying why in the commit.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

PINNED = {
    "Acrobot-v1": {"episode_id": 12, "steps": [0, 35, 70], "branches": [
        [0, 0, 71, True, False, -70.0, "01660085fb702db0"], [0, 1, 81, True, False, -80.0, "6915eaf5a4124939"],
        [35, 0, 72, True, False, -71.0, "560a869c4cd30c0f"], [35, 1, 71, True, False, -70.0, "99b683cf5607ec29"],
        [70, 0, 71, True, False, -70.0, "ea7308c80099eab8"], [70, 1, 71, True, False, -70.0, "c6d77468708e3d69"]]},
    "LunarLander-v3": {"episode_id": 28, "steps": [0, 190, 381], "branches": [
        [0, 0, 372, True, False, 234.2077, "c0086b383f19a083"], [0, 1, 375, True, False, 233.0885, "1e29df9c7b9d522e"],
        [190, 0, 370, True, False, 228.8532, "f1ca890544288ef7"], [190, 1, 366, True, False, 231.7046, "3ce120a7f27a0d63"],
        [381, 0, 382, True, False, 230.6003, "920a197fc74fef21"], [381, 1, 407, True, False, 230.5677, "ede005393bf527b5"]]},
    "LunarLanderContinuous-v3": {"episode_id": 29, "steps": [0, 119, 238], "branches": [
        [0, 0, 239, True, False, 239.8188, "3e0e146b6fe3c7bd"], [0, 1, 239, True, False, 228.1035, "bb94967e4e4b5d1e"],
        [119, 0, 235, True, False, 227.6751, "4534755351361e04"], [119, 1, 235, True, False, 227.6266, "ecd3f6bdd75b2ee6"],
        [238, 0, 264, True, False, 228.0735, "904a9fc159fa8d94"], [238, 1, 239, True, False, 228.1035, "403b3a4dd383e0db"]]},
}


def branch_records(env_id: str, workers: int = 1) -> dict:
    from xrl_core.agents import load_agent
    from xrl_core.assets import bundled
    from xrl_core.counterfactuals import CounterfactualConfig, generate_counterfactuals
    from xrl_core.dataset import load_dataset

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    ds = load_dataset(b.dataset("frozen"), env_id=env_id)
    traj = sorted(ds.trajectories, key=lambda t: t.length)[len(ds.trajectories) // 4]
    steps = tuple(int(x) for x in np.linspace(0, traj.length - 1, 3).astype(int))
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=steps, alternatives=(0, 1)),
                                   workers=workers)

    def actions_key(actions) -> str:
        a = np.ascontiguousarray(np.round(actions, 4) if agent.spec.is_continuous else actions)
        return hashlib.sha256(a.tobytes()).hexdigest()[:16]

    return {"episode_id": int(traj.episode_id), "steps": list(steps),
            "branches": [[br.step, br.action_index, br.length, br.terminated, br.truncated,
                          round(br.episode_return, 4), actions_key(br.actions)] for br in res.branches]}


@pytest.mark.parametrize("env_id", sorted(PINNED))
def test_branches_are_the_pinned_ones(env_id, monkeypatch):
    monkeypatch.setenv("XRL_NO_CACHE", "1")  # played now, not read from a cache
    got = json.loads(json.dumps(branch_records(env_id, workers=2)))  # tuples and numpy scalars as JSON has them
    assert got == PINNED[env_id], "the engine's branches changed (module doc: meant to? then re-pin)"


if __name__ == "__main__":
    print(json.dumps({env_id: branch_records(env_id) for env_id in sorted(PINNED)}))
