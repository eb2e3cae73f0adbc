"""The rollout engine's branches are the ones it played when they were pinned here.

Other tests compare the engines, worker counts and batch sizes with each other; this one anchors
them to recorded results, so that a change meant to be faster cannot change what the branches do
without a test saying so. Per bundled env: one frozen-dataset episode (a quarter of the way up by
length), three branch steps, two alternatives each; per branch its length, end flags, return (4
decimals) and a sha256 of its actions (continuous actions rounded to 4 decimals, so the pin holds
wherever float32 rounds alike). Pinned on 2026-12-14 with the code before and after that day's
engine changes (identical). If a change is *meant* to change the branches, rerun
`python tests/test_pinned_branches.py` and paste its output into PINNED (a continuous env's under its
fingerprint, in PINNED_BY_KERNELS; re-pin or drop the other machines' entries), saying why in the commit.

The acting network runs in float32 torch, whose kernels round differently on another CPU. A discrete
action flips only where two logits nearly tie: Acrobot-v1's and LunarLander-v3's pins hold on both
machines seen and are checked everywhere. A continuous action carries the rounding into the physics:
3 of LunarLanderContinuous-v3's 6 branches differ between the build machine and an AMD EPYC (returns by
up to 2e-4). So its pins are keyed by a fingerprint of the float32 kernels (:func:`kernel_fingerprint`):
a machine whose fingerprint is listed must reproduce its entry exactly (else the engine changed); one
whose fingerprint is not listed passes if it reproduces any entry exactly, and is skipped otherwise,
with a line naming its fingerprint. Pin a new fingerprint from code that passes on a listed machine:
the pin records what the new machine plays, it cannot check it.
"""

from __future__ import annotations

import functools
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
}

# Keyed by kernel_fingerprint(env_id), or, where it was not recorded, by a label naming the machine.
BUILD_MACHINE = "build machine 2026-12-14 (fingerprint not recorded)"
PINNED_BY_KERNELS = {
    "LunarLanderContinuous-v3": {
        "09dc291ab7cdbe98": {"episode_id": 29, "steps": [0, 119, 238], "branches": [  # AMD EPYC (CI), 2026-12-22
            [0, 0, 239, True, False, 239.819, "0812d2acab715711"], [0, 1, 239, True, False, 228.1035, "bb94967e4e4b5d1e"],
            [119, 0, 235, True, False, 227.6752, "05c3ee9f0397c01b"], [119, 1, 235, True, False, 227.6265, "dfce9b5f6577eb6d"],
            [238, 0, 264, True, False, 228.0735, "904a9fc159fa8d94"], [238, 1, 239, True, False, 228.1035, "403b3a4dd383e0db"]]},
        BUILD_MACHINE: {"episode_id": 29, "steps": [0, 119, 238], "branches": [
            [0, 0, 239, True, False, 239.8188, "3e0e146b6fe3c7bd"], [0, 1, 239, True, False, 228.1035, "bb94967e4e4b5d1e"],
            [119, 0, 235, True, False, 227.6751, "4534755351361e04"], [119, 1, 235, True, False, 227.6266, "ecd3f6bdd75b2ee6"],
            [238, 0, 264, True, False, 228.0735, "904a9fc159fa8d94"], [238, 1, 239, True, False, 228.1035, "403b3a4dd383e0db"]]},
    },
}
FINGERPRINT_ROWS = 64


@functools.lru_cache(maxsize=None)
def pinned_episode(env_id: str):
    """(agent, episode): the bundled agent and its frozen-dataset episode a quarter of the way up by length."""
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled(env_id)
    ds = load_dataset(b.dataset("frozen"), env_id=env_id)
    return load_agent(b.agent, env_id), sorted(ds.trajectories, key=lambda t: t.length)[len(ds.trajectories) // 4]


def kernel_fingerprint(env_id: str) -> str:
    """sha256 (16 hex) of the bundled agent's deterministic float32 actions, bit for bit, on the pinned
    episode's first 64 observations: as one batch, and padded to BATCH rows as the engines act
    (``act_rows``). Machines whose float32 kernels round alike here give the same fingerprint."""
    from xrl_core.engines.lockstep import BATCH, act_rows

    agent, traj = pinned_episode(env_id)
    obs = np.asarray(traj.observations[:FINGERPRINT_ROWS])
    alone = np.ascontiguousarray(agent.act(obs, deterministic=True), dtype=np.float32)
    padded = np.ascontiguousarray(act_rows(agent, obs, None, BATCH, agent.spec.is_continuous), dtype=np.float32)
    return hashlib.sha256(alone.tobytes() + padded.tobytes()).hexdigest()[:16]


def branch_records(env_id: str, workers: int = 1) -> dict:
    from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals

    agent, traj = pinned_episode(env_id)
    steps = tuple(int(x) for x in np.linspace(0, traj.length - 1, 3).astype(int))
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=steps, alternatives=(0, 1)),
                                   workers=workers)

    def actions_key(actions) -> str:
        a = np.ascontiguousarray(np.round(actions, 4) if agent.spec.is_continuous else actions)
        return hashlib.sha256(a.tobytes()).hexdigest()[:16]

    return {"episode_id": int(traj.episode_id), "steps": list(steps),
            "branches": [[br.step, br.action_index, br.length, br.terminated, br.truncated,
                          round(br.episode_return, 4), actions_key(br.actions)] for br in res.branches]}


def played(env_id: str, monkeypatch) -> dict:
    monkeypatch.setenv("XRL_NO_CACHE", "1")  # played now, not read from a cache
    return json.loads(json.dumps(branch_records(env_id, workers=2)))  # tuples and numpy scalars as JSON has them


@pytest.mark.parametrize("env_id", sorted(PINNED))
def test_branches_are_the_pinned_ones(env_id, monkeypatch):
    assert played(env_id, monkeypatch) == PINNED[env_id], "the engine's branches changed (module doc: meant to? then re-pin)"


@pytest.mark.parametrize("env_id", sorted(PINNED_BY_KERNELS))
def test_continuous_branches_are_the_ones_pinned_for_these_kernels(env_id, monkeypatch):
    table, fingerprint = PINNED_BY_KERNELS[env_id], kernel_fingerprint(env_id)
    got = played(env_id, monkeypatch)
    if fingerprint in table:
        assert got == table[fingerprint], (f"the engine's branches changed on float32 kernels {fingerprint}"
                                           " (module doc: meant to? then re-pin)")
    elif not any(got == pin for pin in table.values()):
        pytest.skip(f"{env_id}: float32 kernels {fingerprint} are not in PINNED_BY_KERNELS and reproduce no entry;"
                    " pin them: `python tests/test_pinned_branches.py`, paste its entry under that key")


if __name__ == "__main__":
    print(json.dumps({**{env_id: branch_records(env_id) for env_id in sorted(PINNED)},
                      **{env_id: {kernel_fingerprint(env_id): branch_records(env_id)} for env_id in sorted(PINNED_BY_KERNELS)}}))
