"""xrl drift: one moment replayed by every checkpoint; its continuations re-simulate from seed and actions."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from xrl_core.data.assets import bundled
from xrl_core.cli.main import main
from xrl_core.data.dataset import load_dataset
from xrl_core.explain.drift import DriftRow, drift_sentence, parse_checkpoint_choice
from xrl_core.foundations.errors import InvalidParameterError


def bundled_spec(env_id: str):
    from xrl_core.envs.spec import get_env_spec

    return get_env_spec(env_id)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("env_id,episode,step", [("Acrobot-v1", None, None), ("LunarLander-v3", 1610, 44)])
def test_json_names_each_checkpoint_and_every_continuation_resimulates(capsys, env_id, episode, step):
    """The issue's test: each policy with its checkpoint and training step; its continuation, replayed from the
    episode's seed, the recorded actions before the step and its own actions, gives the return it reports."""
    extra = [] if episode is None else ["--trajectory", episode, "--step", step]
    code, out, err = run(capsys, "drift", "--env", env_id, "--checkpoints", "first,last", "--json", "--with-actions",
                         *extra)
    assert code == 0, err
    d = json.loads(out)
    ds = load_dataset(bundled(env_id).dataset("training"), env_id=env_id)
    traj = ds.by_id(d["episode_id"])
    assert d["seed"] == traj.seed and 0 <= d["step"] < traj.length
    policies = d["policies"]
    assert [p["policy"].split()[0] for p in policies] == ["checkpoint", "checkpoint", "final"]
    assert policies[0]["training_step"] < policies[1]["training_step"] and policies[2]["training_step"] is None
    for p in policies:
        env = gym.make(env_id)
        env.reset(seed=int(traj.seed))
        total, ended = 0.0, (False, False)
        for a in list(traj.actions[: d["step"]]) + p["actions"]:
            _, r, term, trunc, _ = env.step(np.asarray(a) if np.ndim(a) else int(a))
            total += float(r)
            ended = (term, trunc)
        assert total == pytest.approx(p["return"], abs=1e-9), p["policy"]
        assert any(ended) and len(traj.actions[: d["step"]]) + len(p["actions"]) == p["length"]
        assert len(p["q"]) == len(bundled_spec(env_id).action_names)
        assert p["q"][p["action_index"]] + float(np.sum(traj.rewards[: d["step"]])) == pytest.approx(p["return"])
        assert 0.0 <= p["probability"] <= 1.0


def test_the_checkpoint_choice():
    ids = [0, 3, 7, 12]
    assert parse_checkpoint_choice(None, ids) == ids and parse_checkpoint_choice("all", ids) == ids
    assert parse_checkpoint_choice("first,last", ids) == [0, 12]
    assert parse_checkpoint_choice("7, first, 7", ids) == [0, 7]
    for bad, words in (("5", "there is no checkpoint 5"), ("x", "takes all, first, last"), ("", "takes all")):
        with pytest.raises(InvalidParameterError, match=words):
            parse_checkpoint_choice(bad, ids)


def row(name, step, index, q):
    return DriftRow(name, None, step, index, f"a{index}", 0.5, q, 0.0, 10, "landed")


def test_the_sentence_compares_the_new_choice_with_the_old_under_the_policy_that_changed():
    rows = [row("checkpoint 0", 0, 1, [0.0, 5.0]), row("checkpoint 4", 4000, 0, [9.0, 2.0]),
            row("final agent", None, 0, [8.0, 1.0])]
    text = drift_sentence(rows, 7)
    assert "changed 1 time over training; last at checkpoint 4 (training step 4,000), from **a1** to **a0**" in text
    assert "The change helped" in text and "7.0 points more" in text and "(9.0 against 2.0" in text
    steady = drift_sentence([row("checkpoint 0", 0, 1, [0.0, 1.0]), row("final agent", None, 1, [0.0, 1.0])], 3)
    assert "did not change over training" in steady


@pytest.mark.parametrize("extra,words", [(["--checkpoints", "99999"], "there is no checkpoint 99999"),
                                         (["--trajectory", "2186", "--step", "5000"], "step"),
                                         (["--top", "0"], "--top")])
def test_bad_input_is_one_line(capsys, extra, words):
    code, _, err = run(capsys, "drift", "--env", "Acrobot-v1", *extra)
    assert code == 2 and err.strip().startswith("error:") and words in err and err.strip().count("\n") == 0, err
