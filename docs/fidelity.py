"""Fidelity of every metric on every bundled dataset: writes docs/FIDELITY.md and assets/fidelity/.

    python docs/fidelity.py                       # all envs, training and frozen data, all 11 metrics
    python docs/fidelity.py --env Acrobot-v1 --kind frozen --episodes 50 --no-assets   # a quick look

For each bundled dataset: ``xrl_core.explain.fidelity.run_fidelity`` with the dashboard's default settings
(50 episodes, frac 0.1, seed 0, top-k 5, top-M 5, the default policy:
the checkpoint that played each episode where the dataset has checkpoints, else the final agent).
Each summary is stored content-keyed in ``assets/fidelity/<key>.json``, where the dashboard's
"Can I trust this metric?" page finds it (``--no-assets`` skips that), and every perturbed
rollout goes to ``runs/fidelity/<env>-<kind>.parquet`` (gitignored), replayable with
``xrl_core.explain.fidelity.replay_record``. The section "Reading" of docs/FIDELITY.md is written by hand
and kept across runs; it is marked stale when a bundled agent changes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from xrl_core.explain import fidelity  # noqa: E402
from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.envs.spec import ENVS, get_env_spec  # noqa: E402
from xrl_core.foundations.errors import AssetNotFoundError  # noqa: E402
from xrl_core.foundations.io import atomic_write_text  # noqa: E402
from xrl_core.metrics import Scorer, report_metrics  # noqa: E402
from xrl_core.explain.report import existing_reading, reading_block, stale_envs  # noqa: E402
from xrl_core.data.summary import format_share  # noqa: E402

# classic on the counterfactual Q is the calibration's reference itself; the paper's metric beside it
ROLLOUT_METRICS = ["v_goal"]
KIND_TITLES = {"training": "episodes recorded during training", "frozen": "episodes of the final (frozen) agent"}


def _iv(d, digits: int = 2) -> str:
    return fidelity._iv_text(d, digits)


def _share_iv(d) -> str:
    return fidelity._iv_text(d, share=True)


def run_one(env_id: str, kind: str, episodes: int, seed: int, assets_dir: Path | None, records_dir: Path | None,
            workers: int | None) -> dict:
    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    ds = load_dataset(b.dataset(kind), env_id=env_id)
    labels = [m.label for m in report_metrics()]
    config = fidelity.FidelityConfig(episodes=episodes, seed=seed)
    policy = fidelity.default_policy_choice(ds)
    started = time.perf_counter()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if now - last[0] > 30 or done == total:
            last[0] = now
            print(f"  {env_id} {kind}: {done}/{total} rollouts, {now - started:.0f} s", file=sys.stderr, flush=True)

    result = fidelity.run_fidelity(agent, ds, labels, config, scorer=Scorer(agent, ds, "tabular"), policy=policy,
                                   workers=workers, progress=progress)
    key = fidelity.result_key(agent.sha256, ds.content_key(), labels, config, policy)
    if assets_dir is not None:
        fidelity.store_result(result, key, assets_dir)
    if records_dir is not None:
        result.write_records(records_dir / f"{env_id}-{kind}.parquet")
    payload = fidelity.result_payload(result, key)
    payload["kind"] = kind
    # Rollout-based metrics beside the others: the same tests with the counterfactual Q (the reference's
    # estimator and horizon, so its Q's are reused from the cache) on the calibration's episodes; no ranking
    # (that would need every episode's counterfactual Q).
    calibrated = [t.episode_id for t in fidelity.calibration_episodes(
        [ds.by_id(i) for i in result.episodes], config)]
    rollout_config = fidelity.FidelityConfig(episodes=None, seed=seed, tests=("window", "deletion"))
    rollout_result = fidelity.run_fidelity(
        agent, ds, ROLLOUT_METRICS, rollout_config, policy=policy, workers=workers, progress=progress,
        q_estimator="rollout", q_params={"horizon": config.reference_horizon}, episode_ids=calibrated)
    payload["rollout_metrics"] = fidelity.result_payload(rollout_result, "not stored")
    payload["wall_s"] = time.perf_counter() - started
    print(f"{env_id} {kind}: {result.branches} rollouts in {payload['wall_s']:.0f} s", file=sys.stderr, flush=True)
    return payload


def section(p: dict) -> list[str]:
    env = get_env_spec(p["env_id"])
    metrics = p["metrics"]
    lines = [f"## {p['env_id']}: {KIND_TITLES.get(p['kind'], p['kind'])}", ""]
    d = p["dataset"]
    lines += [f"{len(p['episodes'])} of {d['episodes']} episodes tested ({p['skipped_short']} too short for a window),"
              f" dataset success rate {format_share(d['success_rate'])}, return range {d['return_range']:.1f};"
              f" {p['branches']:,} perturbed rollouts, {p['env_steps']:,} env steps after the branch points, in"
              f" {p['wall_s']:.0f} s. {p['policy']['description']}", ""]
    cal = p.get("calibration") or {}
    lines += [f"**Power.** {cal.get('line', 'not measured')}", ""]
    allm = fidelity.all_summaries(metrics, cal)
    lines += ["| importance | beats random windows | beats least-important | StateMask score (median) |"
              " windows that changed nothing | window length | deletion area vs position-matched |"
              " deletion area vs random |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for label, m in allm.items():
        w, dl = m["window"], m.get("deletion")
        sm = w["statemask"]["median"]["metric"]
        lines.append(f"| {label} | {_share_iv(w['vs_random']['share'])} | {_share_iv(w['vs_least']['share'])} |"
                     f" {'n/a' if sm is None else f'{sm:.2f}'} | {format_share(w['statemask']['zero_change']['metric'])} |"
                     f" {w['window_length']:.1f} | {_iv(dl['area_position'], 3) if dl else '-'} |"
                     f" {_iv(dl['area'], 3) if dl else '-'} |")
    lines += ["", "Deletion curves, mean return drop / return range at 0, 5, 10, 20, 40 % randomized"
              " (metric order; position-matched; anywhere at random):", "",
              "| metric | by importance | position-matched | at random |", "|---|---|---|---|"]
    for label, m in metrics.items():
        dl = m["deletion"]
        curve = {order: " / ".join(f"{x['mean']:.3f}" for x in dl[order]) for order in fidelity.DELETION_ORDERS}
        lines.append(f"| {label} | {curve['metric']} | {curve['position']} | {curve['random']} |")
    k = next(iter(metrics.values()))["ranking"]["k"]
    lines += ["", f"Counterfactual worse-rate (every other action once, at the top-{p['config']['top_m']} critical"
              f" steps) and the ranking's top-{k} (chance = {k} x success rate; oracle = the top {k} by"
              f" {'length' if env.shorter_is_better else 'return'}):", "",
              "| metric | worse: top-M of top-k | worse: random steps of top-k | worse: top-M of random trajectories |"
              f" top-{k} successes | chance | oracle |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for label, m in metrics.items():
        wr, b = m["worse_rate"], m["ranking"]
        lines.append(f"| {label} | {_share_iv(wr['top_steps'])} | {_share_iv(wr['random_steps'])} |"
                     f" {_share_iv(wr['random_trajectories'])} | {b['top_k_successes']}/{b['k']} |"
                     f" {b['chance_successes']:.2f} | {b['oracle_successes']}/{b['k']} |")
    rm = p.get("rollout_metrics")
    if rm:
        lines += ["", f"With the counterfactual Q (`--q-estimator rollout`, horizon {p['config']['reference_horizon']}) on the"
                  f" calibration's {len(rm['episodes'])} episodes (window and deletion tests, the same calibration):", "",
                  "| metric (rollout Q) | beats random windows | beats least-important | windows that changed nothing |"
                  " deletion area vs position-matched |", "|---|---:|---:|---:|---:|"]
        for label, m in rm["metrics"].items():
            w, dl = m["window"], m["deletion"]
            lines.append(f"| {label} | {_share_iv(w['vs_random']['share'])} | {_share_iv(w['vs_least']['share'])} |"
                         f" {format_share(w['statemask']['zero_change']['metric'])} | {_iv(dl['area_position'], 3)} |")
    lines += ["", fidelity.overall_sentence(metrics, cal), ""]
    lines += [f"- **{label}** ({fidelity.verdict_kind(m, cal)}): {fidelity.verdict(label, m, cal)}"
              for label, m in metrics.items()]
    lines += ["", f"Stored as `assets/fidelity/{p['key']}.json`; agent sha256 `{(p['agent_sha256'] or '')[:12]}`,"
                  f" dataset key `{d['content_key']}`.", ""]
    return lines


def markdown(payloads: list[dict], command: str, total_s: float, reading: str | None) -> str:
    lines = [
        "# Fidelity: do a metric's critical steps matter?",
        "",
        f"Generated by `{command}` from the bundled agents and datasets (assets/) in {total_s / 60:.1f} min of wall",
        "time on a 2-core machine shared with other jobs (the time is a cost, not a benchmark). Rerun it to regenerate this",
        "file and `assets/fidelity/` (what the dashboard page \"Can I trust this metric?\" shows); the section",
        "\"Reading\" is kept across runs, everything else is rewritten. `xrl fidelity` runs the same tests on any",
        "agent and dataset.",
        "",
        "## What is measured",
        "",
        "Following StateMask (NeurIPS'23) and EDGE (NeurIPS'21); the code is `xrl_core/explain/fidelity.py`.",
        "",
        "- **Critical window**: the top 10 % of an episode's steps by I(s_t, a_t) (ceil(0.1 L), at least one), and",
        "  among them the longest run of consecutive steps [t0, t1] (ties: the larger total importance, then the",
        "  earlier; steps tied in importance at the cut are taken earlier first, as `critical_steps` and `top:M`",
        "  take them). Episodes shorter than max(2, ceil(1/frac)) steps (10 at 10 %) are skipped, so the top share",
        "  holds a whole step. From the exact state at t0 its actions are replaced by others: at each step one of",
        "  the actions the agent did not take (the grid cells other than the nearest, for continuous actions),",
        "  seeded per episode; the same draws fill every window of the episode, so the windows differ by position",
        "  only. Then the policy plays on, deterministic, to the end.",
        "- **Controls**, of the same length l and with the same draws: 10 windows at uniformly random positions,",
        "  and the least-important window (lowest total importance). Per episode, the share of the 10 random",
        "  windows whose |R' - R| the critical window exceeds (a tie, e.g. neither moved the return, counts one",
        "  half); **the window fidelity is its mean over episodes**, with a percentile bootstrap 95 % interval",
        "  (2000 resamples of the episodes); 50 % is chance. The same against the least-important window.",
        "- **StateMask's score** `log(l/L) - log(|R' - R| / R_range + 1e-12)` (lower is better) is kept as a column,",
        "  by its median, beside the share of critical windows that changed nothing: a window that changes nothing",
        "  scores about +27, so the score's mean is driven by those windows and is not reported.",
        "- **Calibration, in every run**: a faithful reference, ΔQ of the counterfactual Q (`--q-estimator",
        "  rollout`: each action forced at the exact state of each step, then the policy that plays on after a",
        "  perturbation, its mode, for 50 steps, plus gamma^50 V), and a random importance (uniform per step, seeded)",
        "  go through the same window test. The run has **power** when the reference's interval lies above 50 % and",
        "  random's contains 50 %; without it, the metrics get no verdict.",
        "- **Deletion curve**: randomize the top 0, 5, 10, 20, 40 % of the steps by importance (one branch from the",
        "  first randomized step, every randomized step forced; steps of equal importance, often the many with",
        "  dQ = 0, are taken in the random order), against two controls: the same number of steps drawn within the",
        "  same tenths of the episode as the metric's (**position-matched**, the one to read: a branch from an",
        "  earlier step moves the return more, whatever the metric), and the same share drawn anywhere. The drop",
        "  is `(R - R') / R_range` (0 at 0 %, by definition); the *area* between two curves (metric minus control,",
        "  trapezoids over the share) is positive when the metric's top steps matter more.",
        "- **Worse-rate**: every other action, once, at the top-5 critical steps of the metric's top-5",
        "  trajectories; the share of branches ending worse than the original (a return lower by more than",
        "  max(1e-6, 1 % of the original's |return|): the near-tie rule of `xrl explain`'s counts, so \"worse\"",
        "  means one thing in xrl; for Acrobot a tie in return is broken by length), against 5 random steps of",
        "  the same trajectories and the top-5 critical",
        "  steps of 5 random trajectories (the same 5 for every metric). Wilson 95 % intervals.",
        "- **Ranking**: successes among the metric's top 5 trajectories, against chance (5 x the dataset's success",
        "  rate) and the oracle (the top 5 by return; by length where shorter is better).",
        "",
        "**Who plays after a perturbation.** The policy that played the episode where the dataset names training",
        "checkpoints, else the loaded (final) agent; each section says which. Where the final agent continues an",
        "episode an earlier policy played (or a deterministic policy continues one played by sampling), the return",
        "moves even without a perturbation; the controls share that shift, so the comparisons with them stay fair,",
        "but the scores themselves are lower than for a like-for-like continuation.",
        "",
    ]
    lines += reading_block(reading, stale_envs(reading, {p["env_id"]: p["agent_sha256"] for p in payloads}))
    for p in payloads:
        lines += section(p)
    lines += ["Every perturbed rollout of this run is in `runs/fidelity/<env>-<kind>.parquet` (not in git), one row",
              "per rollout with its window, forced actions, seeds and outcome; `xrl_core.explain.fidelity.replay_record(row,",
              "env_id)` plays it again from its reset seed and checks the recorded return.", ""]
    return "\n".join(lines).rstrip() + "\n"


def stored_one(env_id: str, kind: str, episodes: int, seed: int) -> dict:
    """The summary stored in assets/fidelity/ for the bundled data as it is, without running anything."""
    from xrl_core.foundations.io import file_sha256

    b = bundled(env_id)
    ds = load_dataset(b.dataset(kind), env_id=env_id)
    sha = file_sha256(b.agent)
    key = fidelity.result_key(sha, ds.content_key(), [m.label for m in report_metrics()],
                              fidelity.FidelityConfig(episodes=episodes, seed=seed), fidelity.default_policy_choice(ds))
    payload = fidelity.stored_result(key, sha, ds.content_key())
    if payload is None:
        raise AssetNotFoundError(f"no stored fidelity result for {env_id} {kind} (key {key}); run `python docs/fidelity.py`")
    payload["kind"] = kind
    payload["wall_s"] = payload["elapsed_s"]
    return payload


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", action="append", choices=ENVS.names(), help="only these envs (repeatable)")
    p.add_argument("--kind", action="append", choices=["training", "frozen"], help="only these datasets (repeatable)")
    p.add_argument("--episodes", type=int, default=fidelity.DEFAULT_EPISODES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int)
    p.add_argument("--out", default=str(ROOT / "docs" / "FIDELITY.md"))
    p.add_argument("--no-assets", action="store_true", help="do not write assets/fidelity/")
    p.add_argument("--assets-dir", default=str(ROOT / "assets" / "fidelity"),
                   help="where the summaries go (default assets/fidelity/, where the dashboard finds them)")
    p.add_argument("--from-stored", action="store_true",
                   help="rewrite the page from the results already in assets/fidelity/ (no rollouts; after a change of"
                        " wording)")
    p.add_argument("--records-dir", default=str(ROOT / "runs" / "fidelity"),
                   help="where the per-rollout Parquet files go ('' to skip)")
    args = p.parse_args()
    started = time.perf_counter()
    payloads, missing = [], []
    for kind in args.kind or ("training", "frozen"):
        for env_id in args.env or ENVS.names():
            try:
                if args.from_stored:
                    payloads.append(stored_one(env_id, kind, args.episodes, args.seed))
                    continue
                payloads.append(run_one(env_id, kind, args.episodes, args.seed,
                                        None if args.no_assets else Path(args.assets_dir),
                                        Path(args.records_dir) if args.records_dir else None, args.workers))
            except AssetNotFoundError as exc:
                missing.append(f"{env_id} {kind}: {exc}")
    for m in missing:
        print(f"skipped {m}", file=sys.stderr)
    command = "python docs/fidelity.py" + "".join(f" --env {e}" for e in args.env or ()) + "".join(
        f" --kind {k}" for k in args.kind or ()) + (f" --episodes {args.episodes}" if args.episodes != fidelity.DEFAULT_EPISODES else "") + (
        f" --seed {args.seed}" if args.seed else "")
    out = Path(args.out)
    total = sum(p["wall_s"] for p in payloads) if args.from_stored else time.perf_counter() - started
    atomic_write_text(out, markdown(payloads, command, total, existing_reading(out)))
    print(f"wrote {out} ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
