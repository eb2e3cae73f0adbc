"""README.md's section "What the runs give": every figure it quotes, from the command that gives it.

    python docs/readme_figures.py                        # run the commands, rewrite the section's block
    python docs/readme_figures.py --check                # exit 1 naming the first figure the block has wrong
    python docs/readme_figures.py --check --only stored  # only the figures read from files (seconds)

The block lies between ``<!-- figures:start -->`` and ``<!-- figures:end -->``; each of its sentences
names the command its figures come from:

- the bundled agents: how they were trained (``assets/<env>/manifest.json``), their returns as
  ``python assets/evaluate.py --json`` prints them (its functions, 20 episodes), and apart from them
  the evaluation at the end of training (``final_evaluation`` in each manifest);
- the rankings: ``xrl reproduce --env ENV --json`` on each bundled training dataset, and the tables
  across training seeds in docs/RESULTS.md (those seeds' runs are not bundled, so they are read);
- the counterfactuals of v_goal's LunarLander-v3 pick: ``xrl explain --env LunarLander-v3 --metric
  v_goal --branch-steps top:5 --json`` with its other defaults, and the same with ``--policy final``;
- the fidelity test: the results shipped in assets/fidelity/ (``python docs/fidelity.py``), read;
- the timings: quoted from the doc that measured them, with its date; each is checked to be still
  what that doc says.

A full run plays the counterfactuals twice (minutes on 2 cores; seconds when the cache has them),
20 episodes per agent and three rankings; ``--check`` runs the same, then compares, as
tests/test_cli_docs.py does (the whole check marked slow; ``--only stored`` in the fast tests).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import subprocess
import sys
import textwrap
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from xrl_core.explain import fidelity  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.envs.spec import ENVS  # noqa: E402
from xrl_core.foundations.errors import AssetNotFoundError, XRLError  # noqa: E402
from xrl_core.foundations.io import atomic_write_text  # noqa: E402
from xrl_core.metrics.baselines import band_text  # noqa: E402
from xrl_core.explain.report import PAPER_TABLES, paper_table_for  # noqa: E402
from xrl_core.data.summary import format_share  # noqa: E402

README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "RESULTS.md"
SECTION = "## What the runs give"
START, END = "<!-- figures:start -->", "<!-- figures:end -->"
EXPLAIN_ENV = "LunarLander-v3"
RANKING_ENV = "LunarLanderContinuous-v3"  # the paper's Table 2 env
SUCCESS_ENV = "Acrobot-v1"  # the paper's Table 1 env
# Its 5 most critical steps (the branches a user looks at first; every step with 8 continuations each took
# minutes, too long for the test that checks this section in CI).
EXPLAIN = ["explain", "--env", EXPLAIN_ENV, "--metric", "v_goal", "--branch-steps", "top:5", "--json"]
RECIPES = {"paper": "the paper's recipe (SB3 PPO defaults, the sampled training rollouts recorded)",
           "zoo": "the RL Zoo's recipe"}
KIND_WORDS = {"training": "training", "frozen": "frozen agent"}

# The tables across training seeds are not regenerated here (the seeds' runs are not bundled): the
# README carries the date they were made, tied to the cell it was made for, so a new table is not
# quoted under an old date.
SEED_TABLES = {"date": "2026-12-13", "env": RANKING_ENV, "cell": ("v_goal", "0.3 [0.0, 1.0]"),
               "command": "python assets/build.py --seeds 0,1,2` then `xrl reproduce --draws 20 --seed 0 --runs runs"}

# Timings are quoted from the doc that measured them (what the issue allows: its date and command),
# never measured here. ``says``: what the doc must still say, or the check fails.
TIMINGS = [
    {"text": "all 13 metrics over the 310k-step LunarLander-v3 dataset in 1.4 s, cold", "doc": "docs/SCALING.md",
     "says": ["| all 13 metrics over 310k steps, cold | 1.4 s"], "when": "2026-12-13 23:32 UTC, quiet"},
    {"text": "counterfactuals of every step and alternative of the 131-step v_goal pick (393 branches, one"
             " continuation each by the policy's mode) in 2.31 s: 53.6k branch steps/s, 11.7x a naive loop and"
             " 0.755 of the raw env step rate x cores", "doc": "docs/SCALING.md",
     "says": ["2.31 s tree engine (53.6k steps/s, 0.755 x raw x cores, 11.7x naive", "2026-12-14 09:46, best of 5"],
     "when": "2026-12-14 09:46 UTC, quiet, best of 5"},
    {"text": "the tree engine 4.0x faster than prefix replay on a 1000-step episode", "doc": "docs/SCALING.md",
     "says": ["That turns the O(T^2) replay into O(T): 4.0x", "1.57 s tree", "6.22 s inline", "| 1.3 (09:54) |"],
     "when": "2026-12-14 09:54 UTC, quiet"},
    {"text": "lookahead Q over a 1000-step LunarLanderContinuous-v3 episode in 8.4 s", "doc": "docs/SCALING.md",
     "says": ["takes **8.4 s**", "Measured on a quiet machine** (23:32"], "when": "2026-12-13 23:32 UTC, quiet"},
    {"text": "a 4-panel 300-step video in 2.9 s", "doc": "docs/RENDERING.md",
     "says": ["| MP4 624 x 544 | 1 (default here) | **2.9** |", "load average about 4.5"],
     "when": "2026-12-13, busy: load about 4.5"},
    {"text": "the dashboard's first page 1.93-1.96 s after server health on a relaunch, and counterfactuals +"
             " video at one LunarLander state in 3.2-3.9 s", "doc": "docs/DASHBOARD.md",
     "says": ["| first page interactive, relaunched server, same cache | < 5 s | **1.93-1.96 s** (quiet) |",
              "**3.2-3.9 s** (quiet)"], "when": "2026-12-13, quiet"},
    {"text": "a 10M-step dataset ranked with `xrl rank --stream` in 110-159 s and 685-725 MB", "doc": "docs/SCALING.md",
     "says": ["| rank 10M steps, streamed, tabular | 110-159 s, 685-725 MB | 6.2-8.1 |", "Run 22:46-22:52 UTC"],
     "when": "2026-12-13 22:46-22:52 UTC, busy"},
]


class FiguresError(XRLError):
    """A source the block reads is not what it should be (a doc no longer says a quoted timing, ...)."""


# -- the block: text with named figures in it --------------------------------------------------------
_TOKEN = re.compile("\x00(\\d+)\x00")
_NUMBER = r"[-+]?\d(?:[\d.,]*\d)?%?"


@dataclass
class Unit:
    """One or a few sentences of the block and the figures in them, from one source.

    ``wrap``: the unit is (part of) one bullet; else its lines are laid out one by one (a table).

    ``fig(name, value)`` puts a figure into the text (write the text with it in an f-string);
    :meth:`render` gives the text, :meth:`pattern` a regex that finds the text with any figures in it.
    """

    name: str
    source: str
    wrap: bool = True
    figures: list[tuple[str, str]] = field(default_factory=list)
    template: str = ""

    def fig(self, name: str, value) -> str:
        self.figures.append((name, str(value)))
        return f"\x00{len(self.figures) - 1}\x00"

    def render(self) -> str:
        return _TOKEN.sub(lambda m: self.figures[int(m.group(1))][1], self.template)

    def pieces(self) -> list[str]:
        """The words around the figures, whitespace collapsed: one more piece than figures."""
        return _TOKEN.split(_norm(self.template))[::2]

    def in_order(self) -> list[tuple[str, str]]:
        """The figures (name, value) in the order the text shows them (not always the order they were made)."""
        return [self.figures[int(i)] for i in _TOKEN.findall(self.template)]

    def pattern(self, pieces: int | None = None, strict: bool = False) -> re.Pattern:
        """The words around the figures, and at each figure: its value (``strict``); else its value, a
        number or a stretch of text up to twice the value's length (so that "3.3." is 3.3 and a full stop,
        and a stale "3.2" is read whole)."""
        parts = self.pieces()[:pieces]

        def group(value: str) -> str:
            value = re.escape(_norm(value))
            return f"({value})" if strict else f"({value}|{_NUMBER}|.{{1,{max(40, 2 * len(value))}}}?)"

        groups = [group(v) for _, v in self.in_order()]
        return re.compile("".join(re.escape(p) + (groups[i] if i < len(parts) - 1 else "") for i, p in enumerate(parts)),
                          re.S)


def _norm(text: str) -> str:
    return " ".join(text.split())


def _wrapped(text: str, first: str = "", rest: str = "") -> str:
    return textwrap.fill(text, 110, initial_indent=first, subsequent_indent=rest, break_long_words=False,
                         break_on_hyphens=False)


# -- the sources ----------------------------------------------------------------------------------
def _cli_json(argv: list[str]) -> dict:
    """What ``xrl ARGV`` prints (``--json``), run as a user runs it; its progress goes to our stderr."""
    print(f"running xrl {' '.join(argv)}", file=sys.stderr, flush=True)
    done = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                          text=True)
    if done.returncode != 0:
        raise FiguresError(f"`xrl {' '.join(argv)}` failed (exit {done.returncode}); run it to see why")
    return json.loads(done.stdout)


def _load_script(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def source_manifests() -> dict:
    return {env_id: json.loads((bundled(env_id).folder / "manifest.json").read_text()) for env_id in ENVS.names()}


def source_evaluation() -> dict:
    """Exactly what ``python assets/evaluate.py --json`` prints, env by env (its own function, 20 episodes)."""
    evaluate = _load_script(ROOT / "assets" / "evaluate.py", "xrl_assets_evaluate")
    out = {}
    for env_id in ENVS.names():
        print(f"evaluating the bundled {env_id} agent (assets/evaluate.py, 20 episodes)", file=sys.stderr, flush=True)
        out[env_id] = evaluate.evaluate_env(env_id, 20)
    return out


def source_ranking() -> dict:
    return {env_id: _cli_json(["reproduce", "--env", env_id, "--json"]) for env_id in ENVS.names()}


def source_explain() -> dict:
    return {"episode": _cli_json(EXPLAIN), "final": _cli_json([*EXPLAIN, "--policy", "final"])}


def source_seeds() -> dict:
    """The table of docs/RESULTS.md across training seeds of SEED_TABLES' env (training data): {metric: row}."""
    text = RESULTS.read_text()
    env = SEED_TABLES["env"]
    m = re.search(rf"^### {re.escape(env)}: trajectories recorded during training, (\d+) training seeds.*$", text, re.M)
    if m is None:
        raise FiguresError(f"docs/RESULTS.md has no table across training seeds for {env}: run"
                           f" `{SEED_TABLES['command']}`, or drop its sentence from docs/readme_figures.py")
    lines = text[m.end():].split("\n## ")[0].split("\n### ")[0].splitlines()
    table = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines if ln.startswith("|")]
    head, rows = table[0], {r[0]: dict(zip(table[0], r)) for r in table[2:]}
    col = next(c for c in head if c.startswith("top-k successes"))
    metric, cell = SEED_TABLES["cell"]
    if rows[metric][col] != cell:
        raise FiguresError(f"docs/RESULTS.md's table across seeds changed ({metric}: {rows[metric][col]!r}, was"
                           f" {cell!r}): set SEED_TABLES' date and cell in docs/readme_figures.py to the new run's")
    kept = "> **Kept from an earlier run.**" in text.split("## Across training seeds", 1)[-1]
    return {"seeds": int(m.group(1)), "column": col, "rows": rows, "kept": kept}


def source_fidelity() -> list[dict]:
    """The fidelity results shipped for each bundled dataset as it is now (docs/fidelity.py's key), or None."""
    docs_fidelity = _load_script(ROOT / "docs" / "fidelity.py", "xrl_docs_fidelity")
    out = []
    for kind in ("training", "frozen"):
        for env_id in ENVS.names():
            try:
                payload = docs_fidelity.stored_one(env_id, kind, fidelity.DEFAULT_EPISODES, 0)
            except AssetNotFoundError:
                payload = None
            out.append({"env_id": env_id, "kind": kind, "payload": payload})
    return out


def source_timings() -> list[dict]:
    for t in TIMINGS:
        text = (ROOT / t["doc"]).read_text()
        for s in t["says"]:
            if s not in text:
                raise FiguresError(f"{t['doc']} no longer says {s!r}, which README.md quotes: update TIMINGS in"
                                   " docs/readme_figures.py from what the doc says now (its figure and date)")
    return TIMINGS


SOURCES: dict[str, Callable[[], object]] = {
    "manifests": source_manifests, "evaluation": source_evaluation, "ranking": source_ranking,
    "explain": source_explain, "seeds": source_seeds, "fidelity": source_fidelity, "timings": source_timings,
}
STORED = ("manifests", "seeds", "fidelity", "timings")  # read from files in seconds; the rest run things


# -- the units ------------------------------------------------------------------------------------
def needs(*sources: str):
    """Declare the sources a unit is made from: a partial run (``--only stored``) skips the others."""
    def mark(make):
        make.needs = sources
        return make
    return mark


@needs("manifests")
def unit_training(d) -> Unit:
    u = Unit("the bundled agents' training", "assets/<env>/manifest.json")
    parts = [f"{env_id} on {RECIPES.get(m['preset'], repr(m['preset']) + ' preset')},"
             f" {u.fig(env_id + ' training steps', format(m['timesteps_done'], ','))} steps"
             for env_id, m in d["manifests"].items()]
    algorithm = "/".join(sorted({m["algorithm"] for m in d["manifests"].values()}))
    u.template = (f"**The bundled agents.** Trained with {u.fig('algorithm', algorithm)}: {'; '.join(parts)}"
                  " (`assets/<env>/manifest.json`).")
    return u


@needs("evaluation")
def unit_evaluation(d) -> Unit:
    u = Unit("the bundled agents' returns", "python assets/evaluate.py --json")
    parts, short, first = [], [], None
    for env_id, r in d["evaluation"].items():
        a = r["agent"]
        first = a["first_seed"]
        parts.append(f"{env_id} {u.fig(env_id + ' mean return', format(a['mean_return'], '.1f'))}")
        if not a["meets_target"]:
            short.append(f"{env_id} stays short of its target {a['target']:.0f}")
    episodes = {r["agent"]["episodes"] for r in d["evaluation"].values()}
    u.template = (f"Over {u.fig('episodes', '/'.join(map(str, sorted(episodes))))} deterministic episodes on seeds"
                  f" training never used (from {u.fig('first seed', format(first, ','))}) they score"
                  f" {', '.join(parts[:-1])} and {parts[-1]} (`python assets/evaluate.py --json`; docs/ASSETS.md)"
                  + (f"; {', '.join(short)}." if short else "."))
    return u


@needs("manifests")
def unit_final_evaluation(d) -> Unit:
    u = Unit("the evaluation at the end of training", "final_evaluation in assets/<env>/manifest.json")
    parts, seeds = [], set()
    for env_id, m in d["manifests"].items():
        e = m["final_evaluation"]
        seeds.add(e["seeds"])
        parts.append(f"{env_id} {u.fig(env_id + ' final_evaluation mean return', format(e['mean_return'], '.1f'))}")
    u.template = (f"The evaluation at the end of training, on other seeds ({u.fig('seeds', ', '.join(sorted(seeds)))};"
                  f" `final_evaluation` in each manifest), gave {', '.join(parts)}: the two are different samples.")
    return u


@needs("ranking")
def unit_ranking(d) -> Unit:
    u = Unit(f"v_goal's ranking on {RANKING_ENV}", f"xrl reproduce --env {RANKING_ENV} --json")
    r = d["ranking"][RANKING_ENV]
    base, m = r["baselines"], r["metrics"]["v_goal"]
    k, ch, n = base["k"], m["against_chance"], m["top_k_success_count"]
    s, ret = ch["success_count"], ch["mean_return"]
    paper = PAPER_TABLES[paper_table_for(RANKING_ENV)]["v_goal"][1]
    u.template = (
        f"**`v_goal` does not reproduce the paper's Table 2.** On {RANKING_ENV}'s training data its top"
        f" {u.fig('k', k)} hold {u.fig('v_goal top-k successes', n)} {'landing' if n == 1 else 'landings'}: chance"
        f" {u.fig('chance successes', format(s['expected'], '.2f'))} (band"
        f" {u.fig('chance band of successes', band_text(s['band'], 'success_count'))}; {k} random episodes do at least"
        f" as well {u.fig('P of successes', format_share(s['p']))} of the time), oracle"
        f" {u.fig('oracle successes', format(base['oracle']['success_count'], '.0f'))}; their mean return is"
        f" {u.fig('v_goal top-k mean return', format(m['top5_mean_return'], '.1f'))} (chance"
        f" {u.fig('chance mean return', format(ret['expected'], '.1f'))}, band"
        f" {u.fig('chance band of the mean return', band_text(ret['band'], 'mean_return'))}, P"
        f" {u.fig('P of the mean return', format_share(ret['p']))}; the paper: {u.fig('paper', paper)};"
        f" `xrl reproduce --env {RANKING_ENV} --json`).")
    return u


@needs("ranking")
def unit_denominator(d) -> Unit:
    u = Unit("v_goal's top k against |V(s_final)|", "xrl reproduce --env ENV --json")
    counts = {env_id: (r["metrics"]["v_goal"]["top_k_in_lowest_v_final"], r["baselines"]["k"])
              for env_id, r in d["ranking"].items()}
    listed = ", ".join(f"{env_id} {u.fig(env_id + ' v_goal top-k in the lowest 5%', n)} of {k}"
                       for env_id, (n, k) in counts.items())
    every = all(n == k for n, k in counts.values())
    constant = d["ranking"][RANKING_ENV]["metrics"]["v_goal:final=median_success"]
    u.template = (
        f"`v_goal`'s top 5 lie in the lowest 5% of |V(s_final)| "
        + (f"on every training dataset ({listed}): the literal denominator, V of a terminal state the critic never"
           " learned, drives the ranking." if every else f"not on every training dataset ({listed}).")
        + f" A constant denominator (`v_goal:final=median_success`) puts"
          f" {u.fig('median_success top-k successes on ' + RANKING_ENV, constant['top_k_success_count'])} landings in"
          f" the top 5 on {RANKING_ENV} (`xrl reproduce --env ENV --json`).")
    return u


@needs("seeds")
def unit_seeds(d) -> Unit:
    s = d["seeds"]
    u = Unit("the tables across training seeds", "docs/RESULTS.md, tables across training seeds")
    row = s["rows"]
    col = s["column"]

    def mean(metric):
        return row[metric][col].split(" [")[0]

    u.template = (
        f"Over {u.fig('seeds', s['seeds'])} training seeds of {SEED_TABLES['env']} (docs/RESULTS.md's tables across"
        f" seeds, made on {SEED_TABLES['date']} by `{SEED_TABLES['command']}`{' and kept since' if s['kept'] else ''};"
        f" those runs are not bundled) `v_goal`'s top 5 hold {u.fig('v_goal successes over seeds', mean('v_goal'))} landings"
        f" on average, `v_goal:final=median_success`'s"
        f" {u.fig('median_success successes over seeds', mean('v_goal:final=median_success'))}.")
    return u


@needs("ranking")
def unit_successes(d) -> Unit:
    u = Unit(f"the metrics on {SUCCESS_ENV}", f"xrl reproduce --env {SUCCESS_ENV} --json")
    r = d["ranking"][SUCCESS_ENV]
    k = r["baselines"]["k"]
    paper = PAPER_TABLES[paper_table_for(SUCCESS_ENV)]
    short = {label: m["top_k_success_count"] for label, m in r["metrics"].items() if m["top_k_success_count"] < k}
    of_paper = [label for label in paper if label in short]
    first = (f"every metric of the paper's {len(paper)} has {k} successes in its top {k}, as in the paper's Table 1"
             if not of_paper else f"of the paper's {len(paper)} metrics {len(paper) - len(of_paper)} have {k}"
             f" successes in their top {k}")
    others = "; ".join(f"`{label}` {u.fig(label + ' top-k successes', n)}" for label, n in short.items())
    fewer = f" ({'fewer' if of_paper else 'of the other variants'}: {others})" if short else ""
    u.template = (f"On {SUCCESS_ENV} {first}{fewer}, but chance puts"
                  f" {u.fig('chance successes', format(r['baselines']['chance']['success_count'], '.2f'))} in a random"
                  f" {k} too (`xrl reproduce --env {SUCCESS_ENV} --json`). Nothing was tuned toward the paper's tables.")
    return u


@needs("explain")
def unit_explain(d) -> Unit:
    u = Unit(f"the counterfactuals of v_goal's {EXPLAIN_ENV} pick", "xrl " + " ".join(EXPLAIN))
    e, f = d["explain"]["episode"], d["explain"]["final"]
    o, s, c = e["original"], e["summary"], e["config"]
    sampled = bool(c["stochastic"])
    how = (f"played on {u.fig('continuations', s['samples'])} times by the sampled policy" if sampled
           else "played on once by the policy's mode")
    same = "no clear difference" if sampled else "equal (near-tie rule)"

    def counts(x, who):
        t = x["summary"]
        return (f"{u.fig(who + ': worse', t['worse'])} end worse than the null branch,"
                f" {u.fig(who + ': better', t['better'])} better and {u.fig(who + ': ' + same, t['equal'])} {same}")

    def one(x: float) -> str:  # no "-0.0" for a mean that rounds to zero
        text = format(x, ".1f")
        return "0.0" if text == "-0.0" else text

    null_mean, final_null = one(s["null_return_mean"]), one(f["summary"]["null_return_mean"])
    u.template = (
        f"**Who plays the branches matters.** At the 5 most critical steps of `v_goal`'s {EXPLAIN_ENV} pick (episode"
        f" {u.fig('episode', e['episode_id'])}, return {u.fig('return', format(o['return'], '.1f'))},"
        f" {u.fig('outcome', o['outcome'])}) each alternative action and the agent's own one (the null branch) is {how}"
        f" (`xrl {' '.join(EXPLAIN)}`, its defaults). By the policy that played the episode,"
        f" {u.fig('episode policy', e['played_by']['short'])}, of the {u.fig('alternatives', s['total'])}"
        f" alternatives {counts(e, 'episode policy')}"
        + (" (by the 95% interval of the mean difference)" if sampled else "")
        + f"; by the final agent (`--policy final`), {counts(f, 'final agent')}. Who plays moves the return more than"
          f" the forced action: the null branches average {u.fig('episode policy: null mean', null_mean)}"
          f" with the checkpoint and {u.fig('final agent: null mean', final_null)} with the final agent.")
    return u


@needs("fidelity")
def unit_fidelity(d) -> Unit:
    u = Unit("the fidelity test", "assets/fidelity/ (python docs/fidelity.py)", wrap=False)

    def share(iv) -> str:
        return f"{format_share(iv['mean'])} ({format_share(iv['low'])}-{format_share(iv['high'])})"

    rows = []
    kinds = ("faithful", "partly", "unfaithful", "unclear")
    for r in d["fidelity"]:
        where = f"{r['env_id']}, {KIND_WORDS[r['kind']]}"
        p = r["payload"]
        if p is None:
            rows.append(f"| {where} | not stored for the data as it is now (`python docs/fidelity.py`) |"
                        + " |" * (len(kinds) + 1))
            continue
        cal = p.get("calibration") or {}
        ref = ((cal.get("reference") or {}).get("window") or {}).get("vs_random", {}).get("share")
        rnd = ((cal.get("random") or {}).get("window") or {}).get("vs_random", {}).get("share")
        word = {True: "yes", False: "no", None: "not measured"}[cal.get("power")]
        power = word + (f": reference {share(ref)}" if ref and ref.get("mean") is not None else "") + (
            f", random {share(rnd)}" if rnd and rnd.get("mean") is not None else "")
        verdicts = Counter(fidelity.verdict_kind(m, cal) for m in p["metrics"].values())
        v_goal = fidelity.verdict_kind(p["metrics"]["v_goal"], cal) if "v_goal" in p["metrics"] else "-"
        cells = [str(verdicts.get(k, 0)) for k in kinds] if cal.get("power") is not False else ["no verdict"] * len(kinds)
        rows.append(f"| {where} | {u.fig(where + ': power', power)} |"
                    + "".join(f" {u.fig(where + ': ' + k, c)} |" for k, c in zip(kinds, cells))
                    + f" {u.fig(where + ': v_goal', v_goal.replace('_', ' '))} |")
    u.template = "\n".join([
        "**Can a metric be trusted?** The fidelity test of the 13 metrics on each bundled dataset, as shipped in"
        " `assets/fidelity/` (`python docs/fidelity.py`; docs/FIDELITY.md; the dashboard's page \"Can I trust this"
        " metric?\"). Power: whether the run can tell a faithful importance from a random one, by how often each"
        " one's critical window beats random windows (95% interval; the reference must clear 50%, random must not);"
        " without power no metric gets a verdict. Then how many metrics get each verdict, and `v_goal`'s:",
        "",
        "| data | power (beats random windows) | faithful | partly | unfaithful | unclear | v_goal |",
        "|---|---|---:|---:|---:|---:|---|",
        *rows])
    return u


@needs("timings")
def unit_timings(d) -> Unit:
    u = Unit("the timings", "the docs that measured them", wrap=False)
    items = [f"- {u.fig(t['doc'] + ': ' + t['text'][:50], t['text'])} ({t['doc']},"
             f" {u.fig(t['doc'] + ': ' + t['text'][:50] + ': measured', t['when'])})"
             for t in d["timings"]]
    u.template = "\n".join(["**Speed** on this 2-core machine, as measured in the docs (quiet: load about 1-2; busy:"
                            " other jobs running beside it); not measured again here:", "", *items])
    return u


# The block: paragraphs (bullets), each of units joined by a space.
PARAGRAPHS: list[list[Callable[[Mapping], Unit]]] = [
    [unit_training, unit_evaluation, unit_final_evaluation],
    [unit_ranking, unit_denominator, unit_seeds, unit_successes],
    [unit_explain],
    [unit_fidelity],
    [unit_timings],
]
LEAD = ("_Written by `python docs/readme_figures.py` from the commands named beside each figure;"
        " `python docs/readme_figures.py --check` (run by the tests) fails when one of them gives another figure today._")


def needed_sources(only: str | None) -> list[str]:
    return list(STORED) if only == "stored" else list(SOURCES)


def build_units(data: Mapping) -> list[list[Unit]]:
    """The block's paragraphs, with only the units whose sources are in ``data``."""
    out = []
    for paragraph in PARAGRAPHS:
        units = []
        for make in paragraph:
            if not all(name in data for name in make.needs):
                continue  # a source not read in this (partial) run
            try:
                units.append(make(data))
            except KeyError as exc:
                raise FiguresError(f"{make.__name__}: {exc} is missing from its source {make.needs}; has its JSON"
                                   " changed? Update docs/readme_figures.py") from None
        if units:
            out.append(units)
    return out


def render(paragraphs: list[list[Unit]]) -> str:
    out = [_wrapped(LEAD), ""]
    for units in paragraphs:
        if all(u.wrap for u in units):
            out.append(_wrapped(" ".join(u.render() for u in units), "- ", "  "))
        else:  # line by line: a table row as it is, a list item or a sentence wrapped
            for line in "\n".join(u.render() for u in units).splitlines():
                out.append(line if line.startswith("|") or not line else
                           _wrapped(line[2:], "- ", "  ") if line.startswith("- ") else _wrapped(line))
        out.append("")
    return "\n".join(out).rstrip() + "\n"


# -- README.md ------------------------------------------------------------------------------------
def read_block(text: str) -> str | None:
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        return None
    return text[start + len(START):end]


def with_block(text: str, block: str) -> str:
    """README.md's text with ``block`` between the markers (added in the section if missing)."""
    new = f"{START}\n{block}{END}"
    if read_block(text) is not None:
        start, end = text.find(START), text.find(END) + len(END)
        return text[:start] + new + text[end:]
    at = text.find(f"\n{SECTION}\n")
    if at < 0:
        raise FiguresError(f"README.md has no section {SECTION!r}: add the heading, then run this again")
    body_start = at + len(SECTION) + 2
    nxt = text.find("\n## ", body_start)
    nxt = len(text) if nxt < 0 else nxt + 1
    return text[:body_start] + "\n" + new + "\n\n" + text[nxt:]


def differences(readme_block: str | None, paragraphs: list[list[Unit]], whole: bool) -> str | None:
    """The first figure (or wording) of the README's block that is not what the sources give, or None.

    ``whole``: every source was read, so the block must also be the rendered one word for word."""
    if readme_block is None:
        return f"README.md has no figure block ({START} ... {END}): run `python docs/readme_figures.py`"
    said = _norm(readme_block)
    fix = "; run `python docs/readme_figures.py` to rewrite the block"
    at = 0  # the units are in the block in order: each is looked for after the one before
    for units in paragraphs:
        for u in units:
            found = u.pattern(strict=True).search(said, at)
            if found is not None:
                at = found.end()
                continue
            found = u.pattern().search(said, at)
            if found is None:
                n = len(u.pieces())
                last = max((i for i in range(1, n + 1) if u.pattern(i).search(said, at)), default=0)
                # ``last`` pieces matched: the words after figure ``last - 1`` are not the README's
                where = "at its start" if last == 0 else f"just after its figure {u.in_order()[last - 1][0]!r}"
                return f"README.md's sentence on {u.name} ({u.source}) reads otherwise {where}{fix}"
            for (name, value), got in zip(u.in_order(), found.groups()):
                if _norm(value) != got:
                    return f"README.md says {got!r} for {u.name}, {name}; `{u.source}` gives {_norm(value)!r}{fix}"
            raise AssertionError(f"{u.name}: found with its own figures, but not strictly")  # pragma: no cover
    if whole and said != _norm(render(paragraphs)):
        return f"README.md's figure block differs from what the script writes (words outside the figures){fix}"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="compare README.md's block with the sources; exit 1 if it differs")
    p.add_argument("--only", choices=["stored"], help="only the sources read from files (manifests, docs/RESULTS.md,"
                                                       " assets/fidelity/, the timing docs): seconds, nothing is run")
    p.add_argument("--readme", default=str(README), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.only and not args.check:
        p.error("--only goes with --check: the block is written from every source")
    try:
        data = {name: SOURCES[name]() for name in needed_sources(args.only)}
        paragraphs = build_units(data)
        readme = Path(args.readme)
        if args.check:
            problem = differences(read_block(readme.read_text()), paragraphs, whole=args.only is None)
            if problem:
                print(problem, file=sys.stderr)
                return 1
            print(f"{readme.name}'s figures are what their commands give", file=sys.stderr)
            return 0
        text = readme.read_text()  # read just before writing: others edit the other sections
        atomic_write_text(readme, with_block(text, render(paragraphs)))
    except XRLError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote the figure block of {readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
