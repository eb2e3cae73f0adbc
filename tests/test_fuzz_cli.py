"""Hundreds of bad inputs to every subcommand: each is refused with one clean line, before any work.

Each case runs in process through ``xrl_core.cli.main.main(argv)`` (a handful as real subprocesses)
and must give: a non-zero exit, exactly one line on stderr starting with ``error:``, no traceback,
nothing at the output target (no file, no temp file beside it), and no code run from a hostile
agent file. The cases are generated from a table of bad values per option and subcommand, plus
the probe's own cases (issue 12), each listed by name.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from _evil import bad_datasets, evil_weights_zip, evil_zip, rewrite_zip

from xrl_core.data.assets import bundled
from xrl_core.cli.main import main

LL, LLC, ACRO = "LunarLander-v3", "LunarLanderContinuous-v3", "Acrobot-v1"
HUGE = "99999999999999999999"
INT64_OVER = str(2**63)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Hostile and broken files, made once."""
    root = tmp_path_factory.mktemp("fuzz")
    f = {"root": root, "marker": root / "pwned"}
    agent = bundled(LL).agent
    f["evil_zip"] = evil_zip(agent, root / "evil.zip", f["marker"])
    f["evil_policy_class"] = evil_zip(agent, root / "evil_policy.zip", f["marker"], "policy_class")
    f["evil_weights"] = evil_weights_zip(agent, root / "evil_weights.zip", f["marker"])
    f["no_data_zip"] = rewrite_zip(agent, root / "nodata.zip", lambda d: d.clear())
    (root / "garbage.zip").write_bytes(b"PK\x03\x04" + b"\0" * 64)
    f["garbage_zip"] = root / "garbage.zip"
    (root / "text.zip").write_text("not a zip")
    f["text_zip"] = root / "text.zip"
    (root / "folder").mkdir()
    f["folder"] = root / "folder"
    (root / "binary.md").write_bytes(bytes(range(256)))
    f["binary_md"] = root / "binary.md"
    (root / "a_file").write_text("x")
    f["a_file"] = root / "a_file"
    (root / "ds_ll").mkdir()
    (root / "ds_llc").mkdir()
    f["bad_ll"] = bad_datasets(bundled(LL).dataset("frozen"), root / "ds_ll", continuous=False)
    f["bad_llc"] = bad_datasets(bundled(LLC).dataset("frozen"), root / "ds_llc", continuous=True)
    return f


def _out(root: Path, name: str) -> Path:
    return root / "out" / name


def cases() -> list[tuple[str, object]]:
    """(id, argv builder taking the files dict and returning (argv, target path or None))."""
    out: list[tuple[str, object]] = []

    def add(case_id, build):
        out.append((case_id, build))

    # -- argparse-level: unknown options, missing values, wrong types -------------------------------------
    commands = {
        "envs": ["envs"],
        "collect": ["collect", "--env", LL, "--episodes", "1", "--out", "{out}/c.parquet"],
        "info": ["info", "--env", LL],
        "train": ["train", ACRO, "--timesteps", "64", "--out", "{out}/run"],
        "rank": ["rank", "--env", LL, "--dataset-kind", "frozen"],
        "inspect": ["inspect", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0"],
        "reproduce": ["reproduce", "--env", ACRO, "--dataset-kind", "frozen", "--no-write"],
        "explain": ["explain", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--branch-steps", "0"],
        "render": ["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1",
                   "--out", "{out}/r.png"],
    }
    target_of = {"collect": "c.parquet", "train": "run", "render": "r.png"}

    def build(argv, target=None):
        def make(f):
            o = f["root"] / "out"
            args = [a.replace("{out}", str(o)) for a in argv]
            return args, (o / target) if target else None
        return make

    for cmd, base in commands.items():
        add(f"{cmd}-unknown-option", build([*base, "--bogus-option"], target_of.get(cmd)))
        add(f"{cmd}-stray-positional", build([*base, "stray", "words"], target_of.get(cmd)))
    add("no-command", build([]))
    add("unknown-command", build(["frobnicate"]))

    int_options = {
        "collect": ["--episodes", "--seed"],
        "train": ["--timesteps", "--seed", "--record-every", "--frozen-episodes", "--eval-episodes"],
        "rank": ["--top", "--pick-from"],
        "inspect": ["--trajectory"],
        "reproduce": ["--top"],
        "explain": ["--trajectory", "--top", "--hold", "--samples", "--seed", "--workers"],
        "render": ["--trajectory", "--step", "--hold", "--lead-in"],
    }
    not_ints = ["abc", "1.5", "", "1e3", "0x10", "--", "nan"]
    for cmd, flags in int_options.items():
        for flag in flags:
            for bad in not_ints:
                add(f"{cmd}{flag}={bad!r}", build([*commands[cmd], flag, bad], target_of.get(cmd)))
    float_options = {"explain": ["--equal-tol"], "render": ["--fps", "--scale"]}
    for cmd, flags in float_options.items():
        for flag in flags:
            for bad in ["abc", "", "1,5", "nan", "inf", "-inf", "1e400"]:
                add(f"{cmd}{flag}={bad!r}", build([*commands[cmd], flag, bad], target_of.get(cmd)))
    for cmd, flag in [("collect", "--algo"), ("rank", "--aggregate"), ("rank", "--dataset-kind"),
                      ("explain", "--algo"), ("render", "--dataset-kind")]:
        for bad in ["xyz", "", "ppo2"]:
            add(f"{cmd}{flag}={bad!r}", build([*commands[cmd], flag, bad], target_of.get(cmd)))

    # -- out of range ------------------------------------------------------------------------------------
    ranges = [
        ("collect", "--episodes", ["0", "-1", "10000001"]),
        ("collect", "--seed", ["-1", INT64_OVER, HUGE, "-" + HUGE]),
        ("train", "--timesteps", ["0", "-64", "100000000000"]),
        ("train", "--seed", ["-1", str(2**32), HUGE]),
        ("train", "--record-every", ["0", "-3"]),
        ("train", "--frozen-episodes", ["-1", "10000001"]),
        ("train", "--eval-episodes", ["0", "-1"]),
        ("rank", "--top", ["-1", "-100"]),
        ("rank", "--pick-from", ["0", "-1"]),
        ("inspect", "--trajectory", ["987654", "-1", HUGE]),
        ("reproduce", "--top", ["0", "-5"]),
        ("explain", "--trajectory", ["987654", "-1"]),
        ("explain", "--top", ["0", "-1"]),
        ("explain", "--hold", ["0", "-1"]),
        ("explain", "--samples", ["0", "-1", "1000001"]),
        ("explain", "--seed", ["-1", INT64_OVER, HUGE]),
        ("explain", "--workers", ["0", "-2", "100000"]),
        ("explain", "--equal-tol", ["-1", "-1e-9", "nan", "inf"]),
        ("explain", "--equal-rtol", ["-0.1", "1", "nan", "inf"]),
        ("render", "--trajectory", ["987654", "-1"]),
        ("render", "--step", ["-1", "999999"]),
        ("render", "--hold", ["0", "-1"]),
        ("render", "--lead-in", ["-1", "100000000"]),
        ("render", "--fps", ["0", "-1", "nan", "inf", "100000", "0.5", "61"]),
        ("render", "--scale", ["0", "0.01", "-1", "2.5", "nan", "inf"]),
    ]
    for cmd, flag, values in ranges:
        for bad in values:
            argv = [*commands[cmd], flag, bad]
            if cmd == "explain" and flag == "--samples":
                argv.append("--stochastic")
            if cmd == "render" and flag in ("--fps", "--lead-in", "--hold") or (cmd == "render" and flag == "--step"
                                                                                 and bad == "999999"):
                argv = [a.replace("r.png", "r.gif") for a in argv]
                add(f"{cmd}{flag}={bad}", build(argv, "r.gif"))
                continue
            add(f"{cmd}{flag}={bad}", build(argv, target_of.get(cmd)))

    # -- names: envs, metrics, estimators, parameters ----------------------------------------------------
    for cmd in ("collect", "rank", "inspect", "explain", "render"):
        for bad in ["Foo-v0", "", "lunarlander-v3", "LunarLander-v2", "../../etc/passwd", "os:CartPole-v1",
                    "FrozenLake-v1"]:
            argv = list(commands[cmd])
            argv[argv.index("--env") + 1] = bad
            add(f"{cmd}--env={bad!r}", build(argv, target_of.get(cmd)))
    # CartPole-v1 is derived now; an id naming a module, or an env of unsupported spaces, is still refused.
    for bad in ["Foo-v0", "", "os:CartPole-v1", "CarRacing-v3", "Blackjack-v1"]:
        add(f"train-env={bad!r}", build(["train", bad, "--timesteps", "64", "--out", "{out}/run"], "run"))
        add(f"info--env={bad!r}", build(["info", "--env", bad]))
    bad_metrics = ["vgoal", "", ":", "v_goal:eps=abc", "v_goal:eps=-1", "v_goal:eps=0.1,eps=0.2",
                   "kl:nonsense", "classic:x", "v_goal:zzz=1", "kl:reference=beta,beta_a=-2", "v_goal:eps=nan"]
    for cmd in ("rank", "inspect", "explain"):
        for bad in bad_metrics:
            add(f"{cmd}--metric={bad!r}", build([*commands[cmd], "--metric", bad]))
        for bad in ["eps", "=1", "eps=abc", "zzz=1", "eps=-1"]:
            add(f"{cmd}--param={bad!r}", build([*commands[cmd], "--param", bad]))
        add(f"{cmd}-param-twice", build([*commands[cmd], "--param", "eps=0.1", "--param", "eps=0.2"]))
        add(f"{cmd}-param-in-both", build([*commands[cmd], "--metric", "v_goal:eps=0.1", "--param", "eps=0.2"]))
        for bad in ["bogus", "tabluar", "native", ""]:
            add(f"{cmd}--q-estimator={bad!r}", build([*commands[cmd], "--q-estimator", bad]))
        for bad in ["bins=0", "bins=abc", "zzz=1", "bins", "gamma=2"]:
            add(f"{cmd}--q-param={bad!r}", build([*commands[cmd], "--q-param", bad]))
    for bad in ["bogus", "", "bins=0"]:
        add(f"reproduce--q={bad!r}", build([*commands["reproduce"], "--q-estimator" if "=" not in bad else "--q-param",
                                            bad]))

    # -- rank and reproduce: episode filters and bootstrap intervals ---------------------------------------
    for cmd in ("rank", "reproduce"):
        for flag, bad in [("--draws", "-1"), ("--draws", "1000000000"), ("--draws", "abc"), ("--seed", "abc"),
                          ("--filter", "bogus=1"), ("--filter", "policy=xyz"), ("--filter", "="), ("--filter", "policy"),
                          ("--policy-filter", "xyz")]:
            add(f"{cmd}{flag}={bad!r}", build([*commands[cmd], flag, bad]))
        for bad in ("-1", INT64_OVER):
            add(f"{cmd}--draws-2--seed={bad}", build([*commands[cmd], "--draws", "2", "--seed", bad]))
    for key in ("missing", "a_file"):
        add(f"reproduce--runs={key}", lambda f, k=key: (
            ["reproduce", "--runs", str(f[k] if k in f else f["root"] / "no-such-runs")], None))
    add("reproduce--runs-empty-folder", lambda f: (["reproduce", "--runs", str(f["folder"])], None))

    # -- explain's own syntax ----------------------------------------------------------------------------
    for bad in ["", ",", "v_goal,", ",v_goal", "v_goal,,classic", "v_goal,v_goal", "nope", "v_goal,nope", " "]:
        add(f"explain--compare={bad!r}", build([*commands["explain"], "--compare", bad]))
    add("explain-compare-with-param", build([*commands["explain"], "--compare", "v_goal,classic", "--param", "eps=0.1"]))
    for bad in ["x", "top:0", "top:-1", "top:x", "", "1,,x", "99999", "-1", "top:"]:
        add(f"explain--branch-steps={bad!r}", build([*commands["explain"], "--branch-steps", bad]))
    for bad in ["99", "a", "", ",", "-1", "0,99"]:
        add(f"explain--actions={bad!r}", build([*commands["explain"], "--actions", bad]))
    add("explain-samples-without-stochastic", build([*commands["explain"], "--samples", "3"]))
    for bad in ["99", "fly", "", ",", "-1", "0,fly"]:
        argv = [a.replace("r.png", "r.gif") for a in commands["render"]] + ["--actions", bad]
        add(f"render--actions={bad!r}", build(argv, "r.gif"))

    # -- output paths ------------------------------------------------------------------------------------
    for bad, target in [("x.gif/", "x.gif"), ("x.txt", "x.txt"), ("x", "x"), ("x.mp4/", "x.mp4"), ("", None),
                        ("{out}/../out", None), (".gif", ".gif")]:
        argv = list(commands["render"])
        argv[argv.index("--out") + 1] = bad if bad.startswith("{") or not bad else "{out}/" + bad
        add(f"render--out={bad!r}", build(argv, target))
    for bad, target in [("d.csv", "d.csv"), ("d.parquet/", "d.parquet"), ("", None)]:
        argv = list(commands["collect"])
        argv[argv.index("--out") + 1] = "{out}/" + bad if bad else bad
        add(f"collect--out={bad!r}", build(argv, target))
    add("collect--out-under-a-file", lambda f: (
        ["collect", "--env", LL, "--episodes", "1", "--out", str(f["a_file"] / "d.parquet")], None))
    add("train--out-is-a-file", lambda f: (["train", ACRO, "--timesteps", "64", "--out", str(f["a_file"])], None))
    add("train--out-under-a-file", lambda f: (["train", ACRO, "--timesteps", "64", "--out", str(f["a_file"] / "x")],
                                               None))
    for name, path_of in [("dir", lambda f: f["folder"]), ("dir-slash", lambda f: str(f["folder"]) + "/"),
                          ("binary", lambda f: f["binary_md"]), ("txt", lambda f: f["root"] / "out" / "r.txt"),
                          ("under-a-file", lambda f: f["a_file"] / "r.md")]:
        add(f"reproduce--results={name}",
            lambda f, p=path_of: (["reproduce", "--json", "--results", str(p(f))], None))
        add(f"reproduce--env--results={name}",
            lambda f, p=path_of: (["reproduce", "--env", ACRO, "--results", str(p(f))], None))
    add("reproduce-agent-without-env", build(["reproduce", "--agent", "x.zip"]))
    add("info-nothing", build(["info"]))

    # -- files: agents and datasets ----------------------------------------------------------------------
    agent_files = ["evil_zip", "evil_policy_class", "evil_weights", "no_data_zip", "garbage_zip", "text_zip", "folder",
                   "missing"]
    for cmd in ("collect", "rank", "inspect", "explain"):
        for key in agent_files:
            add(f"{cmd}--agent={key}", lambda f, c=cmd, k=key: (
                [*[a.replace("{out}", str(f["root"] / "out")) for a in commands[c]], "--agent",
                 str(f[k] if k in f else f["root"] / "missing.zip")],
                f["root"] / "out" / target_of[c] if c in target_of else None))
    # who plays the branches: --policy ZIP goes through the same restricted loader
    for cmd in ("explain", "render"):
        base = [a.replace("r.png", "r.gif") for a in commands[cmd]]
        tgt = "r.gif" if cmd == "render" else None
        for key in ("evil_zip", "evil_policy_class", "evil_weights", "garbage_zip", "text_zip", "missing"):
            add(f"{cmd}--policy={key}", lambda f, b=base, k=key, t=tgt: (
                [*[a.replace("{out}", str(f["root"] / "out")) for a in b], "--policy",
                 str(f[k] if k in f else f["root"] / "missing.zip")], f["root"] / "out" / t if t else None))
        for bad in ["nope", "", "episodes", "acrobot.zip"]:
            add(f"{cmd}--policy={bad!r}", build([*base, "--policy", bad], tgt))
        add(f"{cmd}--policy-acrobot-agent", build([*base, "--policy", str(bundled(ACRO).agent)], tgt))
        for key in ("garbage_zip", "text_zip", "folder", "missing"):
            add(f"{cmd}--checkpoints={key}", lambda f, b=base, k=key, t=tgt: (
                [*[a.replace("{out}", str(f["root"] / "out")) for a in b], "--policy", "episode", "--checkpoints",
                 str(f[k] if k in f else f["root"] / "missing.npz")], f["root"] / "out" / t if t else None))
    add("collect-acrobot-agent-for-lunarlander", build([*commands["collect"], "--agent", str(bundled(ACRO).agent)],
                                                        "c.parquet"))
    add("collect-evil-zip-wrong-env", lambda f: (
        ["collect", "--env", ACRO, "--agent", str(f["evil_zip"]), "--out", str(f["root"] / "out" / "c.parquet")],
        f["root"] / "out" / "c.parquet"))
    dataset_cases = ["nan_observation", "inf_observation", "huge_observation", "nan_reward", "inf_reward", "no_rows",
                     "negative_seed", "metadata_list", "metadata_not_json", "metadata_future", "metadata_obs_dim_text",
                     "garbage", "empty", "pickle"]
    for key in dataset_cases:
        add(f"info-{key}", lambda f, k=key: (["info", str(f["bad_ll"][k])], None))
        for cmd in ("rank", "inspect", "explain"):
            add(f"{cmd}--dataset={key}", lambda f, c=cmd, k=key: ([*commands[c], "--dataset", str(f["bad_ll"][k])], None))
        add(f"render--dataset={key}", lambda f, k=key: (
            [*[a.replace("{out}", str(f["root"] / "out")) for a in commands["render"]], "--dataset", str(f["bad_ll"][k])],
            f["root"] / "out" / "r.png"))
    for key in ["nan_action", "out_of_space_action", "ragged_actions", "nan_observation", "inf_reward"]:
        add(f"info-continuous-{key}", lambda f, k=key: (["info", str(f["bad_llc"][k])], None))
        add(f"rank-continuous-{key}", lambda f, k=key: (
            ["rank", "--env", LLC, "--dataset", str(f["bad_llc"][k])], None))
    add("info-discrete-out-of-range-action", lambda f: (["info", str(f["bad_ll"]["out_of_range_action"])], None))
    add("info-dataset-for-another-env", lambda f: (["info", str(bundled(ACRO).dataset("frozen")), "--env", LL], None))
    add("rank-dataset-for-another-env", build(["rank", "--env", LL, "--dataset", str(bundled(ACRO).dataset("frozen"))]))
    for key in ("folder", "missing", "text_zip"):
        add(f"info-file={key}", lambda f, k=key: (["info", str(f[k] if k in f else f["root"] / "missing.parquet")], None))
    return out


CASES = cases()


def test_the_fuzz_suite_is_large():
    assert len(CASES) >= 300, len(CASES)


@pytest.mark.parametrize("build", [c[1] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_cleanly(files, build, capsys):
    argv, target = build(files)
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code not in (0, None), f"accepted: {argv}"
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert not files["marker"].exists(), "code from a hostile agent file ran"
    if target is not None:
        target = Path(target)
        assert not target.exists(), f"{target} was written"
        if target.parent.exists():
            assert not list(target.parent.glob(f".{target.stem}*.tmp*")), "a temp file was left behind"


PROBE_SUBPROCESS = [
    ["collect", "--env", LL, "--episodes", "2", "--seed", str(2**63 - 1), "--out", "{out}/c.parquet"],
    ["train", ACRO, "--timesteps", "64", "--seed", HUGE, "--out", "{out}/run"],
    ["explain", "--env", LL, "--dataset-kind", "frozen", "--stochastic", "--seed", "-1"],
    ["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1", "--fps", "100000",
     "--out", "{out}/r.gif"],
    ["render", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1", "--out", "{out}/x.gif/"],
    ["rank", "--env", LL, "--metric", "v_goal:eps=0.1", "--param", "eps=0.2"],
    ["explain", "--env", LL, "--compare", ""],
    ["collect", "--env", LL, "--agent", "{evil}", "--out", "{out}/c.parquet"],
]


@pytest.mark.parametrize("argv", PROBE_SUBPROCESS, ids=[" ".join(a[:2]) + f"-{i}" for i, a in enumerate(PROBE_SUBPROCESS)])
def test_as_a_real_process(files, argv):
    out = files["root"] / "out"
    argv = [a.replace("{out}", str(out)).replace("{evil}", str(files["evil_zip"])) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", *argv], capture_output=True, text=True,
                          timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert not files["marker"].exists()
    assert not any(p.name.startswith(("c.", "r.", "x.")) for p in out.glob("*")) if out.exists() else True
