"""Issue 30: ``explain`` compared the branches with the file's return although the original was replayed only
to the branch step, so an episode edited after it passed. The original is now replayed to its end once.

A generator: {flip one action, change one reward, end the episode early} x {before, at, after the branch
step, the last step}, and every flip of the end flags; through generate_counterfactuals (what explain,
report, render and the dashboard share) and through ``xrl explain`` (one error: line, nonzero).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from xrl_core.cli.main import main
from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals
from xrl_core.foundations.errors import ReplayMismatchError

ENV = "LunarLander-v3"


@pytest.fixture(scope="module")
def lander(tiny_run):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset

    run = tiny_run(ENV)
    ds = load_dataset(run.frozen_dataset, ENV)
    traj = max(ds.trajectories, key=lambda t: t.length)
    assert traj.length >= 12
    return run, load_agent(run.agent_path, ENV), ds, traj


def _positions(traj) -> dict[str, int]:
    b = traj.length // 3
    return {"before": b // 2, "at": b, "after": (b + traj.length - 1) // 2, "last": traj.length - 1}


def _flip_action(traj, t):
    actions = np.array(traj.actions)
    actions[t] = (int(actions[t]) + 1) % 4
    return dataclasses.replace(traj, actions=actions)


def _change_reward(traj, t):
    rewards = np.array(traj.rewards, dtype=np.float64)
    rewards[t] += 0.5
    return dataclasses.replace(traj, rewards=rewards)


def _end_early(traj, t):  # the file says the episode ended after step t (its flags kept)
    t = max(t, traj.length // 3 + 1)  # the branch step stays in the episode
    return dataclasses.replace(traj, observations=traj.observations[: t + 1], actions=traj.actions[:t],
                               rewards=traj.rewards[:t])


EDITS = {"flip_action": _flip_action, "change_reward": _change_reward, "end_early": _end_early}
FLAGS = [(True, False), (False, True), (True, True), (False, False)]


def _cases():
    out = [(e, p) for e in EDITS for p in ("before", "at", "after", "last")]
    return out


def _config(traj):
    return CounterfactualConfig(branch_steps=(traj.length // 3,), alternatives=(1,))


@pytest.mark.parametrize(("edit", "where"), _cases(), ids=[f"{e}-{p}" for e, p in _cases()])
def test_an_edited_episode_is_refused(lander, edit, where):
    _, agent, _, traj = lander
    forged = EDITS[edit](traj, _positions(traj)[where])
    with pytest.raises(ReplayMismatchError) as e:
        generate_counterfactuals(agent, forged, _config(traj), workers=1)
    msg = str(e.value)
    assert "\n" not in msg and f"episode {traj.episode_id}" in msg, msg
    if edit != "end_early":
        assert f"step {_positions(traj)[where]}" in msg, msg


@pytest.mark.parametrize("flags", FLAGS, ids=[f"terminated={a}-truncated={b}" for a, b in FLAGS])
def test_flipped_end_flags_are_refused(lander, flags):
    _, agent, _, traj = lander
    if flags == (traj.terminated, traj.truncated):
        pytest.skip("the recorded flags themselves")
    forged = dataclasses.replace(traj, terminated=flags[0], truncated=flags[1])
    with pytest.raises(ReplayMismatchError, match=f"episode {traj.episode_id}.*step {traj.length - 1}"):
        generate_counterfactuals(agent, forged, _config(traj), workers=1)


def test_the_genuine_episode_passes(lander):
    _, agent, _, traj = lander
    result = generate_counterfactuals(agent, traj, _config(traj), workers=1)
    assert result.original["return"] == traj.episode_return


@pytest.mark.parametrize("edit", list(EDITS))
def test_xrl_explain_says_so_in_one_line(lander, tmp_path, capsys, monkeypatch, edit):
    from xrl_core.data.dataset import Dataset
    from xrl_core.data.dataset.parquet import save_dataset

    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    run, _, ds, traj = lander
    forged = EDITS[edit](traj, _positions(traj)["after"])
    trajs = [forged if t.episode_id == traj.episode_id else t for t in ds.trajectories]
    path = save_dataset(dataclasses.replace(ds, trajectories=trajs) if dataclasses.is_dataclass(ds)
                        else Dataset(env_id=ENV, trajectories=trajs), tmp_path / "forged.parquet")
    code = main(["explain", "--env", ENV, "--agent", str(run.agent_path), "--dataset", str(path),
                 "--trajectory", str(traj.episode_id), "--branch-steps", str(traj.length // 3), "--actions", "1"])
    out, err = capsys.readouterr()
    assert code != 0
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines[-1].startswith("error: ") and f"episode {traj.episode_id}" in lines[-1], err
    assert "Traceback" not in err
