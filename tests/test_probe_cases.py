"""Each case of the reliability and security probe (issue 12), by name: refused cleanly, naming the cause.

The caches' cases are in test_cache_verify.py, the uploads' in test_fuzz_upload.py, the code
execution in test_agent_zip.py; the broader generated inputs in test_fuzz_cli.py.
"""

from __future__ import annotations

import pytest
from _evil import bad_datasets, evil_zip

from xrl_core.data.assets import bundled
from xrl_core.cli.main import main

LL, LLC, ACRO = "LunarLander-v3", "LunarLanderContinuous-v3", "Acrobot-v1"


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    (root / "ll").mkdir()
    (root / "llc").mkdir()
    (root / "binary.md").write_bytes(bytes(range(256)) * 4)
    (root / "folder").mkdir()
    return {"root": root, "ll": bad_datasets(bundled(LL).dataset("frozen"), root / "ll", continuous=False),
            "llc": bad_datasets(bundled(LLC).dataset("frozen"), root / "llc", continuous=True),
            "marker": root / "pwned", "evil": evil_zip(bundled(LL).agent, root / "evil.zip", root / "pwned")}


def refused(capsys, argv, *needles):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


# -- tracebacks and a hang ---------------------------------------------------------------------------------
def test_collect_seed_at_the_int64_limit(capsys, probe):
    out = probe["root"] / "c.parquet"
    refused(capsys, ["collect", "--env", LL, "--episodes", "2", "--seed", str(2**63 - 1), "--out", out], "--seed")
    assert not out.exists()


def test_stochastic_explain_with_seed_minus_one(capsys):
    refused(capsys, ["explain", "--env", LL, "--dataset-kind", "frozen", "--stochastic", "--seed", "-1"], "--seed")


def test_train_with_a_seed_beyond_numpy(capsys, probe):
    out = probe["root"] / "run"
    refused(capsys, ["train", ACRO, "--timesteps", "64", "--seed", "99999999999999999999", "--out", out], "--seed")
    assert not out.exists()


def test_info_on_metadata_that_is_a_json_list(capsys, probe):
    refused(capsys, ["info", probe["ll"]["metadata_list"]], "not an object")


def test_info_on_zero_rows(capsys, probe):
    refused(capsys, ["info", probe["ll"]["no_rows"]], "no episodes")


@pytest.mark.parametrize("cmd", [["rank"], ["inspect", "--trajectory", "0"], ["explain", "--trajectory", "0"]])
def test_a_nan_observation_never_reaches_torch(capsys, probe, cmd):
    refused(capsys, [cmd[0], "--env", LL, "--dataset", probe["ll"]["nan_observation"], *cmd[1:]],
            "non-finite observation")


def test_render_scale_the_help_allows(probe, capsys):
    out = probe["root"] / "small.gif"
    code = main(["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "2",
                 "--scale", "0.1", "--lead-in", "1", "--out", str(out)])
    assert code == 0 and out.stat().st_size > 0, capsys.readouterr().err


def test_render_fps_beyond_its_range(capsys, probe):
    refused(capsys, ["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1",
                     "--fps", "100000", "--out", probe["root"] / "f.gif"], "--fps", "1..60")


@pytest.mark.parametrize("what", ["folder", "binary.md"])
def test_reproduce_results_checked_before_the_run(capsys, probe, what):
    refused(capsys, ["reproduce", "--results", probe["root"] / what], "--results" if what != "folder" else "is a folder, not a regular file")


# -- wrong or silent results -----------------------------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["info", "rank"])
def test_an_inf_reward_is_refused(capsys, probe, cmd):
    argv = ["info", probe["ll"]["inf_reward"]] if cmd == "info" else ["rank", "--env", LL, "--dataset",
                                                                      probe["ll"]["inf_reward"]]
    refused(capsys, argv, "non-finite reward")


@pytest.mark.parametrize("kind,needle", [("inf_observation", "non-finite observation"),
                                         ("huge_observation", "far outside")])
def test_inf_or_huge_observations_are_refused(capsys, probe, kind, needle):
    refused(capsys, ["info", probe["ll"][kind]], needle)


@pytest.mark.parametrize("cmd", ["info", "rank"])
@pytest.mark.parametrize("kind,needle", [("nan_action", "non-finite action"), ("out_of_space_action", "action space"),
                                         ("ragged_actions", "ragged")])
def test_bad_continuous_actions_are_refused(capsys, probe, cmd, kind, needle):
    argv = ["info", probe["llc"][kind]] if cmd == "info" else ["rank", "--env", LLC, "--dataset", probe["llc"][kind]]
    refused(capsys, argv, needle)


def test_a_metric_parameter_set_twice_is_refused(capsys):
    refused(capsys, ["rank", "--env", LL, "--metric", "v_goal:eps=0.1", "--param", "eps=0.2"], "--metric", "--param",
            "eps")


def test_compare_empty_is_refused(capsys):
    refused(capsys, ["explain", "--env", LL, "--compare", ""], "--compare")


def test_out_with_a_trailing_slash_is_refused(capsys, probe):
    refused(capsys, ["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1",
                     "--out", str(probe["root"] / "x.gif") + "/"], "folder")
    assert not (probe["root"] / "x.gif").exists()


# -- code execution --------------------------------------------------------------------------------------------
def test_the_cli_never_runs_a_hostile_agent_not_even_for_the_wrong_env(capsys, probe):
    for env in (LL, ACRO):
        refused(capsys, ["collect", "--env", env, "--agent", probe["evil"], "--out", probe["root"] / "c2.parquet"],
                "--trust-agent")
    assert not probe["marker"].exists()
