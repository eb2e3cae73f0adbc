"""Unbounded counts and seeds (issue 30: `--hold 1000000000` allocated until memory ran out; `fidelity
--seed` >= 2^63 wrapped in the records).

Generated from the argparse definitions: every integer option of every command x {10^9, 2^63, 2^64}
(the values a count or a seed cannot mean), except the few pairs that are legitimate (a seed of 10^9,
10^9 training steps). Each must be refused with one ``error:`` line before any work: the cases run in
one child process under a memory limit and a per-case time limit, so an allocation or a long run
shows as a failed case.
"""

from __future__ import annotations

import pytest
from _cli_paths import argv_for, commands, flag, run_cases

from xrl_core.cli.common import MAX_EPISODES, SEED_MAX, episode_limit

VALUES = (10**9, 2**63, 2**64)
CASE_TIMEOUT_S = 30
# (option, value) pairs a user may mean: not refused, so not cases.
LEGITIMATE = {("--seed", 10**9), ("--timesteps", 10**9)}
# Options whose argv needs a companion to reach the option's own check.
COMPANIONS = {"--chunk-episodes": ["--stream"]}


def _int_options():
    for name, parser in commands().items():
        for a in parser._actions:
            if a.type is int and a.option_strings:
                yield name, parser, a


def _cases(out_root: str = "/nonexistent"):
    out = []
    for name, parser, a in _int_options():
        for v in VALUES:
            if (flag(a), v) in LEGITIMATE:
                continue
            argv = argv_for(name, parser, {a.dest: str(v)}, out_root)
            argv += COMPANIONS.get(flag(a), [])
            out.append((f"{name} {flag(a)} {v}", argv))
    return out


CASES = _cases()


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("counts")
    (root / "outputs").mkdir()
    return run_cases(_cases(str(root / "outputs")), root, CASE_TIMEOUT_S)


def test_the_generator_covers_the_count_options():
    options = {(n, flag(a)) for n, _, a in _int_options()}
    assert {("explain", "--hold"), ("render", "--hold"), ("explain", "--samples"), ("fidelity", "--controls"),
            ("fidelity", "--seed"), ("rank", "--draws"), ("explain", "--top"), ("fidelity", "--episodes"),
            ("fidelity", "--top-m"), ("train", "--record-every")} <= options
    assert len(CASES) >= 2 * len(options)


@pytest.mark.parametrize("case_id", [c for c, _ in CASES])
def test_a_count_past_its_meaning_is_one_line_before_any_work(results, case_id):
    r = results[case_id]
    lines = r["stderr"].strip().splitlines()
    assert r["code"] == 2, (r["code"], lines[-5:])
    assert len(lines) == 1 and lines[0].startswith("error:"), lines


def test_the_bounds_are_what_the_counts_can_mean(capsys):
    from xrl_core.cli.main import main

    limit = episode_limit("Acrobot-v1")
    base = ["explain", "--env", "Acrobot-v1", "--dataset-kind", "frozen", "--trajectory", "0"]
    assert main([*base, "--hold", str(limit + 1)]) == 2
    err = capsys.readouterr().err
    assert f"--hold must be at most {limit}" in err and "time limit" in err
    assert main([*base, "--top", str(MAX_EPISODES + 1)]) == 2
    assert f"--top must be at most {MAX_EPISODES}" in capsys.readouterr().err
    assert main(["fidelity", "--env", "Acrobot-v1", "--metrics", "v_goal", "--seed", str(SEED_MAX + 1)]) == 2
    assert "--seed" in capsys.readouterr().err

