"""An offline report: one self-contained HTML file that explains one decision of an agent.

The file holds everything it shows: the side-by-side video (MP4, base64), the charts (Vega-Lite
rendered to SVG by vl-convert, in this process, with no network), the verdict, the ranking beside
chance and oracle, the fidelity of the metric when it is known, and the exact commands that
reproduce it. It loads nothing from anywhere, so it opens and plays with no network, from a
mail attachment or a USB stick. Every text taken from data is HTML-escaped.

:func:`build_report` computes what it needs through the same core calls as ``xrl explain`` and
the dashboard (:func:`xrl_core.explain.pipeline.explain`, :func:`xrl_core.render.counterfactual_video`), so
the report, the CLI and the dashboard show the same branches; :func:`report_html` renders an
already computed :class:`ReportContent` (the dashboard's button uses it, without recomputing).
"""

from __future__ import annotations

import base64
import html
import os
import shlex
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import datetime as _dt

from xrl_core import __version__
from xrl_core.counterfactuals.records import CounterfactualConfig
from xrl_core.envs.replay import check_step
from xrl_core.envs.spec import get_env_spec
from xrl_core.explain import sentences, ui_records
from xrl_core.explain.pipeline import explain as explain_pipeline
from xrl_core.foundations.errors import MissingDependencyError, UnsupportedFormatError
from xrl_core.foundations.io import atomic_write_text, check_writable
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.progress import ProgressFn
from xrl_core.metrics import MetricSpec
from xrl_core.metrics.baselines import dq_coverage
from xrl_core.render import counterfactual_subtitles, counterfactual_video


@dataclass
class ReportContent:
    """Everything the report shows, already computed."""

    env_id: str
    metric: str
    dataset_label: str
    n_episodes: int
    top_k: int
    ranking: list[dict]  # ui_records.ranking_records, sorted by importance
    top_k_table: list[dict]  # ui_records.top_k_table: the top k's figures beside chance and oracle
    episode_id: int
    step: int
    steps: list[dict]  # ui_records.step_records of the episode
    critical: list[int]
    result: object  # CounterfactualResult
    video_path: Path | None
    commands: list[str]
    fidelity: dict | None = None  # {"verdict": str, "rows": [{...}]} when known
    agent_sha256: str | None = None
    warnings: list[str] = field(default_factory=list)
    subtitles: str | None = None  # WebVTT of the video (render.counterfactual_subtitles)
    aggregate: str = "mean"  # how the step importances add up to I_tau (the ranking's order)


def _svg(chart) -> str:
    try:
        vlc = lazy_import("vl_convert")
    except ImportError:  # pragma: no cover - a core dependency
        raise MissingDependencyError("the offline report renders its charts with vl-convert:"
                                     " pip install vl-convert-python") from None
    svg = vlc.vegalite_to_svg(chart.to_dict())
    # The SVG is inlined: drop the XML prolog, which is not allowed inside HTML.
    return svg[svg.index("<svg"):] if "<svg" in svg else svg


def _table(rows: Sequence[dict], columns: Sequence[tuple[str, str]], formats: dict | None = None) -> str:
    formats = formats or {}
    head = "".join(f"<th>{html.escape(title)}</th>" for _, title in columns)
    body = []
    for r in rows:
        cells = []
        for key, _ in columns:
            v = r.get(key)
            text = "—" if v is None else (formats[key](v) if key in formats else str(v))
            cells.append(f"<td>{html.escape(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


# Captions of the counterfactual video: one small line, so they sit in the footer strip under the panels.
CUE_STYLE = "video::cue{font-size:13px;line-height:1.25;background:rgba(0,0,0,0.7);color:#fff}"
STYLE = CUE_STYLE + """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',sans-serif;max-width:1100px;margin:2em auto;
padding:0 1.2em;color:#1d1d1d;line-height:1.45}
h1{font-size:1.7em;margin-bottom:.2em} h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}
.sub{color:#666} .headline{font-size:1.15em;padding:.8em 1em;border-radius:6px;background:#eef6ee;border:1px solid #b9dcb9}
.headline.warn{background:#fff6e5;border-color:#f0cf8a} .who{padding:.5em 1em;background:#eef2f8;border-radius:6px}
.warning{padding:.5em 1em;background:#fff3cd;border:1px solid #f0cf8a;border-radius:6px}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em} td,th{border:1px solid #ddd;padding:.25em .6em;text-align:right}
th{background:#f4f4f4} td:first-child,th:first-child{text-align:left}
video{max-width:100%;border:1px solid #ccc;border-radius:4px} pre{background:#f6f6f6;padding:.8em;overflow-x:auto}
.charts svg{max-width:100%;height:auto}
"""


def report_html(c: ReportContent) -> str:
    """The whole report as one HTML string (no external references)."""
    charts = lazy_import("xrl_core.explain.charts")  # altair and pandas: only when a report is drawn
    spec = get_env_spec(c.env_id)
    r = c.result
    s = r.summary
    played = (r.played_by or {}).get("description", "")
    orig = r.original
    headline_class = "headline" if s.get("better", 0) == 0 else "headline warn"
    row = next((x for x in c.steps if x["step"] == c.step), {})
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{esc(f'xrl report: {c.env_id}, episode {c.episode_id}, step {c.step}')}</title>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>Why this path and not another?</h1><p class='sub'>{esc(c.env_id)} · {esc(c.dataset_label)} ·"
        f" metric <b>{esc(c.metric)}</b> · episode {c.episode_id}, step {c.step} · generated"
        f" {esc(_dt.datetime.now().strftime('%Y-%m-%d %H:%M'))} by xrl</p>",
        f"<p class='{headline_class}'>{esc(r.verdict)}</p>",
        f"<p class='who'>{esc(played)}</p>" if played and played not in r.verdict else "",
        *(f"<p class='warning'>{esc(w)}</p>" for w in c.warnings),
        "<h2>1. The task and the episode</h2>",
        f"<p>In <i>{esc(c.env_id)}</i>, {esc(sentences.env_story(c.env_id))}</p>",
        f"<p>Of {c.n_episodes} recorded episodes, ranked by their {esc(c.aggregate)} importance under <b>{esc(c.metric)}</b>,"
        f" episode {c.episode_id} is ranked #{next((x['rank'] for x in c.ranking if x['episode_id'] == c.episode_id), '?')}."
        f" It <b>{esc(sentences.ended(orig['outcome']))}</b> ({orig['length']} steps, a return of"
        f" {float(orig['return']):.1f}).</p>",
        "<h2>2. The decisive moment</h2>",
        f"<p>At step <b>{c.step}</b> the agent chose <b>{esc(str(row.get('action', '?')))}</b>. There the gap"
        f" between its best and worst option (ΔQ) times the radical term R gave an importance of"
        f" {ui_records.fmt_score(float(row.get('importance', float('nan'))))}; critical states (most important steps) are at"
        f" {esc(', '.join(f'#{i + 1} step {t}' for i, t in enumerate(c.critical)))}.</p>",
        "<div class='charts'>" + _svg(charts.importance_timeline(c.steps, c.critical, c.step)) + "</div>",
        "<h2>3. What would have happened otherwise</h2>",
        f"<p>From the exact state at step {c.step}, each other action was forced"
        + (f" for {int(r.config.get('hold', 1))} steps" if int(r.config.get("hold", 1)) > 1 else " once")
        + " and the policy played on to the end of the episode; so was the agent's own action (the <i>null"
        " branch</i>). Each alternative is compared with the null branch, not with the recorded episode: "
        + (f"each was played on {int(s.get('samples', 1))} times by the sampled policy, and an alternative is worse or"
           " better only where the 95% interval of its mean return difference from the null branch excludes 0."
           if s.get("rule") == "interval" else
           "one deterministic rollout each, so each verdict rests on one rollout (near-ties count as the same).")
        + " First panel: the original (what happened); then the null branch; then one panel per alternative"
        + (" (the first of its continuations)." if s.get("rule") == "interval" else ".") + "</p>",
    ]
    if c.video_path is not None:
        data = base64.b64encode(Path(c.video_path).read_bytes()).decode()
        track = ""
        if c.subtitles:
            vtt = base64.b64encode(c.subtitles.encode()).decode()
            track = (f"<track kind='captions' label='step, action, importance' srclang='en' default"
                     f" src='data:text/vtt;base64,{vtt}'>")
        parts.append("<video controls autoplay muted loop playsinline preload='auto'"
                     f" src='data:video/mp4;base64,{data}'>{track}</video>")
    parts.append("<ul>" + "".join(f"<li>{esc(t.replace('**', ''))}</li>"
                                  for t in sentences.what_if_sentences(r, spec, c.step)) + "</ul>")
    parts.append(_table(_alternative_rows(r, c.step), [
        ("action_name", "forced action"), ("samples", "rollouts"), ("mean_return", "return (mean)"),
        ("null_return", "own action, played on"), ("return_change", "Δ return"), ("interval", "95% interval of Δ"),
        ("compared", "vs own action played on")],
        {"mean_return": lambda v: f"{v:.1f}", "null_return": lambda v: f"{v:.1f}", "return_change": lambda v: f"{v:+.1f}"}))
    parts.append(f"<p class='sub'>What happened: the recorded episode scored {float(orig['return']):.1f}"
                 f" ({orig['length']} steps, {esc(str(orig['outcome']))}).</p>")
    parts.append("<div class='charts'>" + _svg(charts.branch_distribution(
        ui_records.distribution_records(r), "return", "episode return").properties(width=520)) + "</div>")
    parts += ["<h2>4. Is the ranking better than chance?</h2>",
              f"<p>The top {c.top_k} episodes under {esc(c.metric)} against {c.top_k} episodes drawn at random"
              f" (chance) and the {c.top_k} best by outcome (oracle).</p>",
              _table(c.top_k_table, [("figure", "figure"), ("top_k", f"top {c.top_k}"), ("chance", "chance"),
                                     ("chance_band", "chance band (5-95%)"),
                                     ("p_chance", f"P({c.top_k} random do at least as well)"), ("oracle", "oracle")],
                     {k: (lambda v: f"{v:.2f}") for k in ("top_k", "chance", "oracle")}),
              _table(c.ranking[: c.top_k], [("rank", "rank"), ("episode_id", "episode"), ("importance", "I_tau"),
                                            ("return", "return"), ("length", "length"), ("outcome", "outcome")],
                     {"importance": ui_records.fmt_score, "return": lambda v: f"{v:.1f}"})]
    parts.append("<h2>5. Can this metric be trusted here?</h2>")
    if c.fidelity:
        parts.append(f"<p>{esc(c.fidelity.get('verdict', ''))}</p>")
        if c.fidelity.get("rows"):
            row = c.fidelity["rows"][0]
            pairs = [{"figure": k, "value": f"{v:.3g}" if isinstance(v, float) else str(v)}
                     for k, v in row.items() if k != "metric"]
            parts.append(_table(pairs, [("figure", "figure (mean [95% interval])"), ("value", c.metric)]))
    else:
        parts.append("<p>Not measured for this data: run <code>xrl fidelity</code> to test whether this metric's"
                     " critical states move the outcome more than random ones.</p>")
    parts += ["<h2>6. Reproduce it</h2>", "<pre>" + esc("\n".join(c.commands)) + "</pre>",
              f"<p class='sub'>Agent sha256 {esc((c.agent_sha256 or '')[:16])} · xrl {esc(_version())}</p>",
              "</body></html>"]
    return "\n".join(p for p in parts if p)


def _alternative_rows(result, step: int) -> list[dict]:
    """One row per alternative at ``step``: its mean return beside the null branch's, the difference, its
    interval where sampled, and the verdict."""
    sampled = result.summary.get("rule") == "interval"
    return [{**c, "interval": f"{c['low']:+.1f} .. {c['high']:+.1f}" if c.get("low") is not None else None,
             "compared": "no clear difference" if sampled and c["compared"] == "equal" else c["compared"]}
            for c in result.comparisons_at(step)]


def _version() -> str:
    return __version__


def check_report_path(out: str | os.PathLike) -> Path:
    path = Path(out)
    if path.suffix.lower() != ".html" or str(out).endswith(("/", os.sep)):
        raise UnsupportedFormatError(f"cannot write {out}: the report is one .html file; give a name like report.html")
    return check_writable(path)


def reproduce_commands(env_id: str, metric: str, episode_id: int, step: int, policy: str | None,
                       agent: str | None = None, dataset: str | None = None, out: str = "report.html",
                       source_options: Sequence[str] = (), scoring_options: Sequence[str] = (),
                       checkpoints: str | None = None, top_k: int = 5) -> list[str]:
    """The commands that give the report's numbers again. ``source_options`` (e.g. ``--env-module M``,
    ``--algo DQN``, ``--trust-agent``, ``--dataset-kind frozen``) go to every command, ``scoring_options``
    (``--q-estimator``, ``--q-param``, ``--aggregate``) to those that score: without them the commands
    would rank with the defaults and give other numbers than the report's."""
    base = (["--env", env_id] + (["--agent", agent] if agent else []) + (["--dataset", dataset] if dataset else [])
            + list(source_options))
    pol = (["--policy", policy] if policy else []) + (["--checkpoints", checkpoints] if checkpoints else [])
    scoring = ["--metric", metric, *scoring_options]
    pick = ["--top", str(top_k)] if top_k != 5 else []
    q = shlex.join
    return [q(["xrl", "rank", *base, *scoring, "--top", str(max(5, top_k)), *(["--pick-from", str(top_k)] if pick else [])]),
            q(["xrl", "explain", *base, *scoring, "--trajectory", str(episode_id), "--branch-steps", str(step), *pick,
               *pol, "--json"]),
            q(["xrl", "render", *base, "--trajectory", str(episode_id), "--step", str(step), *pol, "--out",
               "branches.mp4"]),
            q(["xrl", "report", *base, *scoring, *pick, "--trajectory", str(episode_id), "--step", str(step), *pol,
               "--out", out])]


def report_content(dataset, scores, rows: list[dict], top_k: int, episode_id: int, step: int, result, video_path,
                   agent_sha256: str | None = None, dataset_label: str = "", commands: Sequence[str] = (),
                   fidelity: dict | None = None) -> ReportContent:
    """A :class:`ReportContent` from what a front-end already computed (scores, ranking rows, the
    counterfactual result at ``step`` and its video): shared by ``xrl report`` and the dashboard."""
    spec = get_env_spec(dataset.env_id)
    traj = dataset.by_id(episode_id)
    own = scores.by_id(episode_id)
    critical = ui_records.critical_steps(own, min(5, traj.length))
    report = ui_records.top_k_report(spec, rows, top_k)
    warnings = [report["v_final"]["warning"]] if (report.get("v_final") or {}).get("warning") else []

    if (coverage := dq_coverage(*scores.dq_zero_counts()))["warning"]:
        warnings.append(coverage["warning"])

    return ReportContent(
        env_id=dataset.env_id, metric=scores.metric.label, dataset_label=dataset_label or f"{dataset.kind} dataset",
        n_episodes=len(dataset), top_k=top_k, ranking=list(rows), top_k_table=ui_records.top_k_table(report),
        episode_id=int(episode_id), step=int(step), steps=ui_records.step_records(traj, own, spec, critical),
        critical=critical, result=result, video_path=None if video_path is None else Path(video_path),
        commands=list(commands), fidelity=fidelity, agent_sha256=agent_sha256, warnings=warnings,
        subtitles=counterfactual_subtitles(result, traj, step, own.importance), aggregate=scores.aggregate)


def build_report(scorer, metric: str = "v_goal", episode_id: int | None = None, step: int | None = None,
                 policy=None, top_k: int = 5, dataset_label: str = "", commands: Sequence[str] = (),
                 fidelity: dict | None = None, progress: ProgressFn | None = None,
                 aggregate: str = "mean", render_progress: ProgressFn | None = None) -> ReportContent:
    """Score (trajectory importance by ``aggregate``), pick (the paper's rule unless ``episode_id``),
    branch at ``step`` (default: the most critical step) and render the video (``render_progress``: its
    frames); ``policy`` is a :class:`xrl_core.counterfactuals.policies.PolicySource`."""
    spec_metric = MetricSpec.parse(metric)
    dataset = scorer.dataset
    scores = scorer.score_dataset(spec_metric, aggregate=aggregate)
    rows = ui_records.ranking_records(dataset, scores)
    eid = int(episode_id) if episode_id is not None else int(ui_records.pick_record(rows, top_k)["episode_id"])
    traj = dataset.by_id(eid)
    step = ui_records.critical_steps(scores.by_id(eid), 1)[0] if step is None else check_step(traj, int(step))
    ex = explain_pipeline(scorer, spec_metric, episode_id=eid, config=CounterfactualConfig(branch_steps=(step,)),
                          top_k=top_k, scores=scores, policy=policy, progress=progress, aggregate=aggregate)
    video = counterfactual_video(ex.result, traj, step, progress=render_progress)
    return report_content(dataset, scores, rows, top_k, eid, step, ex.result, video, scorer.agent.sha256,
                          dataset_label, commands, fidelity)


def write_report(content: ReportContent, out: str | os.PathLike) -> Path:
    path = check_report_path(out)
    atomic_write_text(path, report_html(content))
    return path


def require_report_support() -> None:
    """Fail before any work when the chart renderer is missing."""
    try:
        vl_convert = lazy_import("vl_convert")
    except ImportError:
        raise MissingDependencyError("the offline report renders its charts with vl-convert:"
                                     " pip install vl-convert-python") from None

