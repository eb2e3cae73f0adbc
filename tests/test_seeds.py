"""Tables across training seeds: mean and range of every top-k figure, and `xrl reproduce --runs`."""

from __future__ import annotations

import shutil

import pytest

from xrl_core.cli.main import main
from xrl_core.explain.report import (
    MetricRow,
    ReproduceResult,
    seed_summary,
    seeds_markdown,
)


def _result(length, ret, successes, rho, chance_success):
    row = MetricRow("v_goal", length, ret, successes / 5, rho, 5, (1, 2, 3, 4, 5), 1, ret, int(length),
                    top_k_success_count=successes)
    base = {"chance": {"mean_length": 100.0, "mean_return": -10.0, "success_count": chance_success},
            "oracle": {"mean_length": 50.0, "mean_return": 200.0, "success_count": 5.0}}
    return ReproduceResult("LunarLander-v3", "training", {"v_goal": row}, {}, {}, baselines=base)


def test_seed_summary_is_the_mean_and_range_over_seeds():
    s = seed_summary([_result(100, 10.0, 1, 0.5, 1.0), _result(200, 40.0, 3, None, 2.0), _result(300, 70.0, 2, 0.1, 3.0)])
    assert s["seeds"] == 3
    assert s["rows"]["v_goal"]["mean_length"] == (200.0, 100.0, 300.0)
    assert s["rows"]["v_goal"]["mean_return"] == (40.0, 10.0, 70.0)
    assert s["rows"]["v_goal"]["success_count"] == (2.0, 1.0, 3.0)
    assert s["rows"]["v_goal"]["spearman"] == pytest.approx((0.3, 0.1, 0.5))  # a seed without one is left out
    assert s["rows"]["chance"]["success_count"] == (2.0, 1.0, 3.0)
    assert s["rows"]["oracle"]["mean_return"] == (200.0, 200.0, 200.0)
    text = "\n".join(seeds_markdown("LunarLander-v3", "training", s, [0, 1, 2], [200.0, 210.0, 190.5]))
    assert "3 training seeds (0, 1, 2)" in text and "seed 2: 190.5" in text
    assert "| v_goal | 200.0 [100.0, 300.0] | 40.0 [10.0, 70.0] | 2.0 [1.0, 3.0] | 0.30 [0.10, 0.50] |" in text


def test_reproduce_runs_adds_the_across_seeds_tables(tiny_run, tmp_path, capsys, monkeypatch):
    run = tiny_run("Acrobot-v1")
    for seed in (0, 1):
        shutil.copytree(run.out_dir, tmp_path / "runs" / "Acrobot-v1" / f"seed{seed}")
    out = tmp_path / "RESULTS.md"
    assert main(["reproduce", "--runs", str(tmp_path / "runs"), "--results", str(out), "--top", "2"]) == 0
    text = out.read_text()
    assert "## Across training seeds" in text and "### Acrobot-v1: trajectories recorded during training, 2" in text
    assert "--runs" in text.split("\n")[2]  # the command that regenerates the page says so


@pytest.mark.parametrize("layout, message", [(None, "not a folder"), ("one", "two or more complete training runs")])
def test_reproduce_runs_bad_input(tiny_run, tmp_path, capsys, layout, message):
    root = tmp_path / "runs"
    if layout == "one":
        shutil.copytree(tiny_run("Acrobot-v1").out_dir, root / "Acrobot-v1" / "seed0")
    code = main(["reproduce", "--runs", str(root), "--no-write"])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
