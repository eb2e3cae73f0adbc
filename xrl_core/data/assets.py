"""The bundled agents and datasets in ``assets/<env id>/``.

Each folder holds ``agent.zip``, ``training.parquet`` (episodes recorded while the agent trained),
``frozen.parquet`` (the final agent) and ``manifest.json``. They are rebuilt by
``python assets/build.py`` (see docs/ASSETS.md). ``XRL_ASSETS`` points elsewhere.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import AssetNotFoundError

DATASET_KINDS = ("training", "frozen")
# The envs xrl ships an agent and datasets for (assets/build.py builds them). Registered is not bundled:
# an env a plugin registers (docs/EXTENDING.md) comes with none.
BUNDLED_ENV_IDS = ("Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3")
REBUILD_HINT = "rebuild them with `python assets/build.py` (docs/ASSETS.md)"


def assets_root() -> Path:
    env = os.environ.get("XRL_ASSETS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "assets"


@dataclass(frozen=True)
class BundledAssets:
    env_id: str
    folder: Path

    @property
    def agent(self) -> Path:
        return self._existing(self.folder / "agent.zip")

    def dataset(self, kind: str = "training") -> Path:
        if kind not in DATASET_KINDS:
            raise AssetNotFoundError(f"unknown bundled dataset kind {kind!r}; choose one of {', '.join(DATASET_KINDS)}")
        return self._existing(self.folder / f"{kind}.parquet")

    @property
    def manifest(self) -> dict:
        path = self.folder / "manifest.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def _existing(self, path: Path) -> Path:
        if not path.exists():
            raise AssetNotFoundError(f"bundled asset {path} is missing for {self.env_id}; {REBUILD_HINT}")
        return path


def has_bundled(env_id: str) -> bool:
    """Whether xrl ships an agent and datasets for ``env_id`` (``BUNDLED_ENV_IDS``); an env a plugin
    registers, or one derived from Gymnasium, has none."""
    return env_id in BUNDLED_ENV_IDS


def bundled(env_id: str) -> BundledAssets:
    if not has_bundled(env_id):
        get_env_spec(env_id)  # an unknown id is refused as such
        raise AssetNotFoundError(
            f"{env_id} has no bundled agent or datasets (only {', '.join(BUNDLED_ENV_IDS)} do); pass --agent ZIP and"
            f" --dataset FILE, e.g. from `xrl train {env_id} --timesteps 50000 --out runs/mine`")
    return BundledAssets(env_id, assets_root() / env_id)


def resolve_agent(env_id: str, agent: str | os.PathLike | None) -> Path:
    return Path(agent) if agent else bundled(env_id).agent


def resolve_dataset(env_id: str, dataset: str | os.PathLike | None, kind: str = "training") -> Path:
    return Path(dataset) if dataset else bundled(env_id).dataset(kind)
