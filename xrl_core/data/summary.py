"""Summaries of datasets, shared by ``xrl info`` and the dashboard."""

from __future__ import annotations

import numpy as np

from xrl_core.data.dataset import Dataset, EpisodeFacts
from xrl_core.envs.spec import get_env_spec
from xrl_core.data.trajectory import FROZEN_POLICY


def _distribution(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {}
    q = np.percentile(x, [0, 25, 50, 75, 100])
    return {"mean": float(np.mean(x)), "std": float(np.std(x)), "min": float(q[0]), "p25": float(q[1]),
            "median": float(q[2]), "p75": float(q[3]), "max": float(q[4])}


def dataset_summary(ds: Dataset | EpisodeFacts) -> dict:
    """Size, return/length distribution, outcomes and origin, from the per-episode scalars alone (so a
    :class:`~xrl_core.data.dataset.EpisodeFacts` read without the steps gives the same summary)."""
    spec = get_env_spec(ds.env_id)
    cols = ds.episode_columns()
    returns, lengths, terminated = cols["return"], cols["length"], cols["terminated"]
    ts = cols["collected_at_timestep"]
    training = ts[ts != FROZEN_POLICY]
    success = [spec.is_success(float(r), bool(term)) for r, term in zip(returns, terminated)]
    return {
        "path": str(ds.path) if ds.path else None,
        "env_id": ds.env_id,
        "kind": ds.kind,
        "episodes": len(ds),
        "steps": ds.total_steps,
        "return": _distribution(returns),
        "length": _distribution(lengths.astype(float)),
        "success_rate": float(np.mean(success)) if success else 0.0,
        "terminated": int(terminated.sum()),
        "truncated": int(cols["truncated"].sum()),
        "sources": {
            "frozen_policy": int(np.sum(ts == FROZEN_POLICY)),
            "during_training": int(len(training)),
            "training_timesteps": [int(training.min()), int(training.max())] if len(training) else None,
        },
        "episodes_without_seed": len(ds.unreplayable_ids),  # imported without one: they rank, but do not replay
        "schema_version": ds.metadata.get("schema_version"),
        "agent_sha256": ds.agent_sha256,
        "versions": {k: ds.metadata.get(k) for k in ("gymnasium_version", "sb3_version", "xrl_version")},
    }


def format_share(x: float) -> str:
    """A share as a percentage that reads 0% or 100% only when it is exactly that (99.6% is not 100%)."""
    text = f"{x:.0%}"
    if text in ("0%", "100%") and x not in (0.0, 1.0):
        text = f"{x:.1%}"
        if text in ("0.0%", "100.0%"):
            text = "<0.1%" if x < 0.5 else ">99.9%"
    return text


def format_summary(s: dict) -> str:
    r, l = s["return"], s["length"]
    src = s["sources"]
    lines = [
        f"{s['path'] or '(in memory)'}: {s['env_id']}, {s['kind']} dataset",
        f"  episodes {s['episodes']}, steps {s['steps']}, success rate {format_share(s['success_rate'])}"
        f" (terminated {s['terminated']}, truncated {s['truncated']})",
        f"  return  mean {r['mean']:.1f} ± {r['std']:.1f}  min {r['min']:.1f}  median {r['median']:.1f}  max {r['max']:.1f}",
        f"  length  mean {l['mean']:.1f}  min {l['min']:.0f}  median {l['median']:.0f}  max {l['max']:.0f}",
    ]
    if src["during_training"]:
        lo, hi = src["training_timesteps"]
        lines.append(f"  from training: {src['during_training']} episodes, started at timesteps {lo}..{hi}")
    if src["frozen_policy"]:
        lines.append(f"  from the final agent: {src['frozen_policy']} episodes")
    if s.get("episodes_without_seed"):
        lines.append(f"  without a reset seed: {s['episodes_without_seed']} episodes (imported; they rank, but cannot be"
                     " replayed, branched or rendered)")
    return "\n".join(lines)
