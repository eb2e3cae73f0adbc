"""The policy that acted: checkpoints saved by training, branches played by them, refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.agents.checkpoints import CheckpointError, open_checkpoints
from xrl_core.cli.main import main
from xrl_core.training.collect import run_episodes
from xrl_core.data.dataset import load_dataset, save_dataset
from xrl_core.counterfactuals.policies import checkpoint_agent, resolve_policy_source
from xrl_core.engines.spec import BranchSpec
from xrl_core.engines.jobs import run_branches


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def zoo_run(tmp_path_factory):
    """A tiny zoo-preset run: sampled rollouts and deterministic checkpoint episodes, 2 envs."""
    from xrl_core.training.presets import train

    out = tmp_path_factory.mktemp("zoo_run")
    return train("Acrobot-v1", timesteps=2048, seed=3, out_dir=out, frozen_episodes=2, eval_episodes=2,
                 hyperparams={"n_envs": 2, "n_steps": 256, "n_epochs": 1}, checkpoint_every=0, preset="zoo",
                 eval_every=512, eval_checkpoint_episodes=2)


def test_every_recorded_episode_names_saved_checkpoints(tiny_run):
    run_ = tiny_run("Acrobot-v1")
    ds = load_dataset(run_.training_dataset)
    assert ds.metadata["schema_version"] == 2 and ds.has_checkpoints
    store = open_checkpoints(run_.checkpoints, "Acrobot-v1", ds.checkpoints["run_id"])
    for traj in ds.trajectories:
        assert traj.checkpoint_ids and traj.checkpoint_starts[0] == 0
        assert set(traj.checkpoint_ids) <= set(store.ids)
        # A checkpoint's weights predate the episode's first action.
        assert store.timestep(traj.checkpoint_ids[0]) <= traj.collected_at_timestep
    # Weights only, without the critic: acting does not need it.
    assert not any(k.startswith("value_net") for k in store.state(store.ids[0]))


def test_deterministic_checkpoint_episodes_are_reproduced_by_their_checkpoint(zoo_run):
    ds = load_dataset(zoo_run.training_dataset)
    agent = load_agent(zoo_run.agent_path, "Acrobot-v1")
    source = resolve_policy_source(agent, ds)
    assert source.kind == "episode"
    det = [t for t in ds.trajectories if t.policy == "deterministic"]
    assert len(det) >= 4 and len({t.checkpoint_ids for t in det}) >= 2
    for traj in det:
        policy = source.for_trajectory(traj).for_step(0)
        again = run_episodes(policy, "Acrobot-v1", [traj.seed], deterministic=True)[0]
        assert np.array_equal(again.actions, traj.actions), traj.episode_id


def test_sampled_training_actions_are_likely_under_their_checkpoint(tiny_run):
    run_ = tiny_run("LunarLander-v3")
    ds = load_dataset(run_.training_dataset)
    agent = load_agent(run_.agent_path, "LunarLander-v3")
    source = resolve_policy_source(agent, ds)
    for traj in ds.trajectories[:3]:
        policies = source.for_trajectory(traj)
        for t in range(0, traj.length, 7):
            p = policies.for_step(t).action_probs(traj.observations[t:t + 1])[0, int(traj.actions[t])]
            assert np.isfinite(np.log(p)) and p > 0


def test_explain_json_names_the_checkpoint_and_its_branches_resimulate(tiny_run, capsys):
    run_ = tiny_run("Acrobot-v1")
    ds = load_dataset(run_.training_dataset)
    traj = max(ds.trajectories, key=lambda t: t.length)
    code, out, err = run(capsys, "explain", "--env", "Acrobot-v1", "--agent", str(run_.agent_path), "--dataset",
                         str(run_.training_dataset), "--trajectory", str(traj.episode_id), "--branch-steps", "0,3",
                         "--deterministic", "--json")  # the checkpoint's mode: one rollout each, replayed below
    assert code == 0, err
    d = json.loads(out)
    played = d["played_by"]
    ckpt = traj.checkpoint_at(0)
    assert played["kind"] == "episode" and [c["id"] for c in played["checkpoints"]] == [ckpt]
    assert f"checkpoint {ckpt}" in played["description"] and played["description"] in d["verdict"]
    # Re-simulating every branch with that checkpoint gives the returns explain reported.
    agent = load_agent(run_.agent_path, "Acrobot-v1")
    store = open_checkpoints(run_.checkpoints)
    policy = checkpoint_agent(agent, store, ckpt)
    specs = [BranchSpec.hold(b["step"], b["action"]) for b in d["branches"]]
    rollouts = run_branches(policy, traj, specs, workers=1)
    for b, r in zip(d["branches"], rollouts):
        assert float(traj.rewards[: b["step"]].sum() + r.rewards.sum()) == pytest.approx(b["return"], abs=0)
    # --policy final answers the other question and says so.
    code, out, _ = run(capsys, "explain", "--env", "Acrobot-v1", "--agent", str(run_.agent_path), "--dataset",
                       str(run_.training_dataset), "--trajectory", str(traj.episode_id), "--branch-steps", "0",
                       "--policy", "final", "--json")
    assert code == 0 and json.loads(out)["played_by"]["kind"] == "final"
    assert "improved since" in json.loads(out)["verdict"]


def test_branches_follow_the_checkpoint_of_each_branch_step():
    """An episode played across a rollout boundary: each branch step gets the weights that acted there."""
    from dataclasses import replace

    from xrl_core.counterfactuals.policies import PolicySource

    class Store:
        ids = [4, 5]

        def timestep(self, i):
            return 1000 * i

    traj_like = type("T", (), {})()
    source = PolicySource("episode", agent=None, store=Store())
    source._loaded = {4: "policy-4", 5: "policy-5"}
    from xrl_core.data.trajectory import Trajectory

    traj = Trajectory(0, 1, np.zeros((11, 2), np.float32), np.zeros(10, np.int64), np.zeros(10), True, False,
                      collected_at_timestep=4100, checkpoint_ids=(4, 5), checkpoint_starts=(0, 6))
    assert [source.agent_for(traj, t) for t in (0, 5, 6, 9)] == ["policy-4", "policy-4", "policy-5", "policy-5"]
    assert "checkpoints 4 (training step 4,000) and 5 (training step 5,000)" in source.describe(traj, [2, 7])
    assert "checkpoint 4 " in source.describe(traj, [2])
    with pytest.raises(ValueError):
        replace(traj, checkpoint_starts=(0, 10))  # a start past the last step
    del traj_like


def _old_schema_copy(src, dst):
    """The same episodes in a schema-1 file: no checkpoint columns, no checkpoints entry."""
    import pyarrow.parquet as pq

    table = pq.read_table(src)
    meta = json.loads(table.schema.metadata[b"xrl"])
    meta["schema_version"] = 1
    meta.pop("checkpoints", None)
    table = table.drop_columns(["checkpoint_ids", "checkpoint_starts"])
    pq.write_table(table.replace_schema_metadata({b"xrl": json.dumps(meta).encode()}), dst)


def test_old_schema_files_load_and_episode_policy_is_refused_with_the_fix(tiny_run, tmp_path, capsys):
    run_ = tiny_run("Acrobot-v1")
    old = tmp_path / "old.parquet"
    _old_schema_copy(run_.training_dataset, old)
    ds = load_dataset(old)
    assert len(ds) == len(load_dataset(run_.training_dataset)) and not ds.has_checkpoints
    assert all(t.checkpoint_ids == () for t in ds.trajectories)
    base = ["explain", "--env", "Acrobot-v1", "--agent", str(run_.agent_path), "--dataset", str(old),
            "--trajectory", str(ds.trajectories[0].episode_id), "--branch-steps", "0", "--json"]
    code, _, err = run(capsys, *base, "--policy", "episode")
    assert code == 2 and "no checkpoints" in err and "--policy final" in err and len(err.strip().splitlines()) == 1
    code, out, _ = run(capsys, *base)  # no checkpoints: the default is the loaded agent, and it says so
    assert code == 0 and json.loads(out)["played_by"]["kind"] == "final"


@pytest.mark.parametrize("damage", ["missing", "other_run", "corrupt", "lacks_one", "not_npz"])
def test_bad_checkpoint_files_are_refused_in_one_line(tiny_run, tmp_path, capsys, damage):
    run_ = tiny_run("Acrobot-v1")
    folder = tmp_path / damage
    folder.mkdir()
    ds_path = folder / "training.parquet"
    shutil.copy(run_.training_dataset, ds_path)
    ck = folder / "checkpoints.npz"
    if damage == "other_run":
        store = open_checkpoints(run_.checkpoints)
        from xrl_core.agents.checkpoints import save_checkpoints

        save_checkpoints(ck, "Acrobot-v1", "PPO", "another-run",
                         {i: (store.timestep(i), store.state(i)) for i in store.ids})
    elif damage == "corrupt":
        data = bytearray(run_.checkpoints.read_bytes())
        data[len(data) // 2: len(data) // 2 + 64] = b"\0" * 64
        ck.write_bytes(bytes(data))
    elif damage == "lacks_one":
        ds = load_dataset(run_.training_dataset)
        store = open_checkpoints(run_.checkpoints)
        from xrl_core.agents.checkpoints import save_checkpoints

        keep = [i for i in store.ids if i != ds.trajectories[-1].checkpoint_ids[-1]]
        save_checkpoints(ck, "Acrobot-v1", "PPO", ds.checkpoints["run_id"],
                         {i: (store.timestep(i), store.state(i)) for i in keep})
    elif damage == "not_npz":
        ck.write_text("hello")
    ds = load_dataset(ds_path)
    traj = ds.trajectories[-1]
    code, _, err = run(capsys, "explain", "--env", "Acrobot-v1", "--agent", str(run_.agent_path), "--dataset",
                       str(ds_path), "--trajectory", str(traj.episode_id), "--branch-steps", "0")
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    assert {"missing": "missing beside it", "other_run": "another-run", "corrupt": "corrupt",
            "lacks_one": "lacks checkpoint", "not_npz": "not an xrl checkpoint file"}[damage] in err


def test_resaving_keeps_the_checkpoint_columns(tiny_run, tmp_path):
    ds = load_dataset(tiny_run("Acrobot-v1").training_dataset)
    again = load_dataset(save_dataset(ds, tmp_path / "again.parquet"))
    assert again.checkpoints == ds.checkpoints
    assert [t.checkpoint_ids for t in again] == [t.checkpoint_ids for t in ds]
    assert [t.checkpoint_starts for t in again] == [t.checkpoint_starts for t in ds]


def test_the_checkpoint_file_never_unpickles(tmp_path):
    """A checkpoint file holding a pickled object is refused, not loaded (np.load allow_pickle=False)."""
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.savez(tmp_path / "checkpoints.npz", __meta__=np.array([Evil()], dtype=object))
    with pytest.raises(CheckpointError):
        open_checkpoints(tmp_path / "checkpoints.npz")
    assert not marker.exists()


def test_another_agent_file_can_play_the_branches_and_render_names_who_played(tiny_run, tmp_path, capsys):
    run_ = tiny_run("Acrobot-v1")
    ds = load_dataset(run_.training_dataset)
    traj = ds.trajectories[0]
    base = ["--env", "Acrobot-v1", "--agent", str(run_.agent_path), "--dataset", str(run_.training_dataset),
            "--trajectory", str(traj.episode_id)]
    code, out, err = run(capsys, "explain", *base, "--branch-steps", "0", "--policy", str(run_.agent_path), "--json")
    assert code == 0, err
    played = json.loads(out)["played_by"]
    assert played["kind"] == "file" and "agent.zip" in played["description"]
    gif = tmp_path / "b.gif"
    code, _, err = run(capsys, "render", *base, "--step", "1", "--out", str(gif), "--quiet")
    assert code == 0 and gif.exists(), err
    assert f"checkpoint {traj.checkpoint_at(1)}" in err  # the CLI says who played the branches it shows


def test_long_episodes_across_many_rollouts_keep_every_checkpoint_they_name(tmp_path):
    """Episodes of 500 steps over 128-step rollouts, every 3rd rollout recorded: an episode names up
    to five checkpoints, and the pruning of unneeded weights keeps all of them."""
    from xrl_core.training.presets import train

    r = train("Acrobot-v1", timesteps=6000, seed=0, out_dir=tmp_path, record_every=3, frozen_episodes=1,
              eval_episodes=1, hyperparams={"n_steps": 128, "n_epochs": 1}, checkpoint_every=0)
    ds = load_dataset(r.training_dataset)
    store = open_checkpoints(r.checkpoints, run_id=ds.checkpoints["run_id"])
    assert max(len(t.checkpoint_ids) for t in ds.trajectories) >= 3
    assert {i for t in ds.trajectories for i in t.checkpoint_ids} <= set(store.ids)
    assert all(t.checkpoint_ids[0] % 3 == 0 for t in ds.trajectories)  # episodes begin in recorded rollouts
    assert len(store.ids) < r.manifest["rollouts"]  # unneeded rollouts are not written


def test_data_recorded_by_another_agent_is_not_said_to_be_played_by_the_loaded_one(tiny_run, zoo_run):
    # A dataset collected by agent B, explained with --agent A: the verdict said "played by the final agent,
    # which also played this episode", and --policy episode blamed missing training checkpoints.
    from xrl_core.training.collect import collect

    loaded = load_agent(tiny_run("Acrobot-v1").agent_path, "Acrobot-v1")
    recorder = load_agent(zoo_run.agent_path, "Acrobot-v1")
    ds = collect(recorder, 1, seed=0)
    traj = ds.trajectories[0]
    sentence = resolve_policy_source(loaded, ds).describe(traj)
    assert "which also played this episode" not in sentence
    assert "recorded by another agent" in sentence and recorder.sha256[:12] in sentence
    with pytest.raises(CheckpointError, match="recorded by another agent .*pass the agent that recorded it"):
        resolve_policy_source(loaded, ds, "episode")
    # The fidelity tests say so too (they said "the final agent played every tested episode").
    from xrl_core.explain.fidelity import policy_sentence

    said = policy_sentence(resolve_policy_source(loaded, ds), ds.trajectories)
    assert "played every tested episode" not in said and f"another agent (sha256 {recorder.sha256[:12]})" in said
    # Its own recorder plays it: as before.
    assert resolve_policy_source(recorder, ds, "episode").describe(traj) == (
        "Branches are played by the final agent, which also played this episode.")
