"""The guided demo's content for one selection, computed once and then served from a verified store.

Everything the guided demo shows (the pick, its most critical step, the branches there against the
null branch, the side-by-side video and its subtitles, the metric's measured fidelity) is one *demo
bundle*: a JSON entry of the verified cache (header with its namespace, key and sha256) and the MP4
beside it, whose sha256 the entry records. Its key covers every input: the agent file, the dataset
file, the checkpoints file that plays the branches, the metric choice, who plays, top-k and this
module's format. The bundled datasets ship their default bundles in ``assets/demo/`` (written by
``python assets/build.py --demo``), so a fresh server shows the demo without loading torch; ``xrl
warm`` writes the same bundle into the cache for any agent and dataset.

A bundle is served only if its header, key and video checksum all verify; anything else is ignored
(and a cache copy removed), and the page computes the bundle again.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from xrl_core.agents.checkpoints import FILE_NAME
from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.counterfactuals.records import CounterfactualConfig, CounterfactualResult, _current_words, _stored
from xrl_core.data.assets import assets_root
from xrl_core.envs.spec import get_env_spec
from xrl_core.explain import ui_records
from xrl_core.explain.fidelity import DEFAULT_REFERENCE_HORIZON, default_policy_choice, known_fidelity
from xrl_core.explain.metric_choice import make_scorer, score_choice
from xrl_core.explain.pipeline import explain
from xrl_core.foundations.cache import _header, cache_dir, cache_enabled, content_key, read_json_entry, write_json_entry
from xrl_core.foundations.io import atomic_write_bytes, content_sha256, json_default
from xrl_core.metrics.rollout_q import rollout_importance
from xrl_core.render import counterfactual_video
from xrl_core.render.captions import counterfactual_subtitles
from xrl_core.render.paths import counterfactual_paths
from xrl_core.render.plan import plan_grid_video

DEMO_FORMAT = 3
NAMESPACE = "demo"


def shipped_dir() -> Path:
    """Where the bundled datasets' demo bundles ship: ``assets/demo/`` (``XRL_ASSETS`` moves it)."""
    return assets_root() / "demo"


def checkpoints_sha256(dataset_path: str | Path | None, metadata: Mapping | None) -> str | None:
    """The sha256 of the checkpoints file a dataset names (it plays the branches of its training
    episodes), or None where it names none or the file is missing."""
    meta = (metadata or {}).get("checkpoints") if isinstance(metadata, Mapping) else None
    if not meta or dataset_path is None:
        return None
    name = meta.get("file", FILE_NAME) if isinstance(meta, Mapping) else FILE_NAME
    path = Path(dataset_path).parent / str(name)
    return content_sha256(path) if path.is_file() else None


def demo_key(agent_sha256: str, dataset_sha256: str, checkpoints: str | None, choice: Mapping, policy: str,
             top_k: int) -> str:
    """The key of a demo bundle: every file and setting the guided demo's content depends on."""
    return content_key(NAMESPACE, DEMO_FORMAT, agent_sha256, dataset_sha256, checkpoints, dict(choice), str(policy),
                       int(top_k))


def _valid(payload) -> bool:
    return (isinstance(payload, dict) and payload.get("format") == DEMO_FORMAT
            and all(k in payload for k in ("episode_id", "critical_step", "result", "video_sha256", "subtitles",
                                           "video_size", "moment")))


def _video_ok(path: Path, sha256: str) -> bool:
    if not path.is_file():
        return False
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest() == sha256


def _locations(key: str) -> list[tuple[Path, bool]]:
    """Where a bundle may be: shipped with the assets (read only), then the cache."""
    out = [(shipped_dir() / f"{key}.json", True)]
    if cache_enabled():
        out.append((cache_dir() / NAMESPACE / f"{key}.json", False))
    return out


def stored_demo(key: str) -> tuple[dict, Path] | None:
    """The verified bundle of ``key`` and its video's path, or None. A shipped bundle that fails a check is
    ignored (never served); a cached one is removed."""
    for path, shipped in _locations(key):
        if not path.is_file():
            continue
        if shipped:  # read_json_entry removes what fails; never touch the shipped assets
            payload = _read_shipped(path, key)
        else:
            payload = read_json_entry(path, NAMESPACE, key, _valid)
        if payload is None:
            continue
        video = path.with_suffix(".mp4")
        if _video_ok(video, payload["video_sha256"]):
            return payload, video
        if not shipped:
            path.unlink(missing_ok=True)
            video.unlink(missing_ok=True)
    return None


def _read_shipped(path: Path, key: str) -> dict | None:
    try:
        head, _, body = path.read_bytes().partition(b"\n")
        if json.loads(head) != _header(NAMESPACE, key, body):
            return None
        payload = json.loads(body)
        return payload if _valid(payload) else None
    except (OSError, ValueError):
        return None


def write_demo(key: str, payload: dict, video: Path, folder: Path | None = None) -> Path:
    """Store a bundle (the video first, then the entry that vouches for it; both written atomically) in
    ``folder`` (default: the cache). Returns the entry's path."""
    folder = Path(folder) if folder is not None else cache_dir() / NAMESPACE
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{key}.mp4"
    data = Path(video).read_bytes()
    atomic_write_bytes(target, data)
    payload = {**payload, "format": DEMO_FORMAT, "video_sha256": hashlib.sha256(data).hexdigest()}
    entry = folder / f"{key}.json"
    write_json_entry(entry, NAMESPACE, key, payload)
    return entry


# Fidelity verdicts (xrl_core.explain.fidelity.verdict_kind) under which a metric's critical step is shown as "the
# decisive moment"; under any other (no power, unclear, unfaithful, never measured) the moment is the
# counterfactual Q's instead.
PASSING = ("faithful", "partly")


def choose_moment(agent, dataset, traj, metric_step: int, trust: Mapping | None, source, samples: int = 1,
                  progress=None) -> dict:
    """Which step of the picked episode the demo calls its most decisive moment, by a fixed rule:

    - the metric's most critical step where the metric passes its fidelity test on this data
      (:data:`PASSING`);
    - else the step where the counterfactual Q (estimator ``rollout``: each action forced at the exact
      state, then the policy that acted plays on for the fidelity reference's horizon, plus gamma^H V)
      spreads most: ΔQ = max_a Q - min_a Q, the earliest of equal ones. The continuation is the one the
      demo's branches use: the mode where they play the mode, the mean of ``samples`` sampled ones where
      they sample (a moment the mode singles out can show no difference once the policy samples). The
      branches are the evidence there, whatever the metric's fidelity.

    Returns ``{"rule": "metric" | "counterfactual", "step", "metric_step", "delta_q" (per step, or None),
    "horizon"}``."""
    if trust is not None and trust.get("kind") in PASSING:
        return {"rule": "metric", "step": int(metric_step), "metric_step": int(metric_step), "delta_q": None,
                "horizon": None}
    horizon = DEFAULT_REFERENCE_HORIZON
    dq = rollout_importance(agent, dataset, [traj], params={"horizon": horizon, "samples": int(samples)},
                            policy=source, progress=progress)[int(traj.episode_id)]
    return {"rule": "counterfactual", "step": int(np.argmax(dq)), "metric_step": int(metric_step),
            "delta_q": [float(x) for x in dq], "horizon": int(horizon), "samples": int(samples)}


def build_demo(agent, dataset, choice, policy: str | None = None, top_k: int = 5, scorer=None, scores=None,
               progress=None, render_progress=None, moment_progress=None) -> tuple[dict, Path]:
    """Compute the guided demo's content for ``dataset`` under ``choice`` (a MetricChoice): the paper's pick
    under the metric, its most decisive moment (:func:`choose_moment`), the branches there (and the null
    branch) played by
    ``policy`` (``episode`` / ``final``; None: the dataset's default), the video and its subtitles.
    Returns the payload (without its checksum fields) and the video file."""
    policy = policy or default_policy_choice(dataset)
    source = resolve_policy_source(agent, dataset, policy, None)
    if scorer is None:
        scorer = make_scorer(agent, dataset, choice)
    if scores is None:
        scores = score_choice(scorer, choice)
    rows = ui_records.ranking_records(dataset, scores)
    pick = ui_records.pick_record(rows, top_k)
    traj = dataset.by_id(pick["episode_id"])
    steps = scores.by_id(traj.episode_id)
    trust = known_fidelity(agent.sha256, dataset, choice.label, policy, choice.q_estimator, choice.q_params_dict,
                           top_k)
    resolved = CounterfactualConfig().resolved(traj)  # sampled continuations where the episode was sampled
    moment = choose_moment(agent, dataset, traj, ui_records.critical_steps(steps, 1)[0], trust, source,
                           resolved.samples if resolved.stochastic else 1, moment_progress)
    step = moment["step"]
    step_rows = ui_records.step_records(traj, steps, agent.spec, [step])
    config = CounterfactualConfig(branch_steps=(step,))
    result = explain(scorer, choice.metric, episode_id=traj.episode_id, config=config, top_k=top_k, scores=scores,
                     aggregate=choice.aggregate, progress=progress, policy=source).result
    video = counterfactual_video(result, traj, step, progress=render_progress)

    height, width = plan_grid_video(result.env_id, counterfactual_paths(result, traj, step), step).frame_size
    subtitles = counterfactual_subtitles(result, traj, step, steps.importance)
    resolved = config.resolved(traj)
    payload = {
        "env_id": dataset.env_id, "episode_id": int(traj.episode_id), "critical_step": int(step),
        "chosen_action": step_rows[step]["action"], "length": int(traj.length), "n_episodes": len(dataset),
        "metric": choice.label, "q_estimator": choice.q_estimator, "policy": policy, "top_k": int(top_k),
        "stochastic": bool(resolved.stochastic), "samples": int(resolved.samples),
        "pick": pick, "report": ui_records.top_k_report(agent.spec, rows, top_k),
        "result": _stored(result), "subtitles": subtitles, "trust": trust, "video_size": [int(height), int(width)],
        "moment": moment,
    }
    return _plain(payload), Path(video)


def result_of(payload: Mapping):
    """The bundle's counterfactual result, judged by this version's rules (the branches are what the bundle
    vouches for; comparisons, summary and verdict are made again from them)."""
    spec = get_env_spec(payload["env_id"])
    return _current_words(CounterfactualResult.from_dict(payload["result"], spec), spec)


def _plain(obj):
    """JSON-ready: numpy scalars and arrays as numbers and lists."""
    return json.loads(json.dumps(obj, default=json_default))


def copy_demo(entry: Path, folder: Path) -> Path:
    """Copy a stored bundle (entry and video) into ``folder`` (the shipped assets)."""
    folder.mkdir(parents=True, exist_ok=True)
    for src in (entry, entry.with_suffix(".mp4")):
        shutil.copyfile(src, folder / src.name)
    return folder / entry.name
