"""The app's pages, by key (their files are under dashboard/views/)."""

from __future__ import annotations

PAGES = {
    "overview": "views/overview.py",
    "guided": "views/guided.py",
    "compare": "views/compare.py",
    "ranking": "views/ranking.py",
    "trajectory": "views/trajectory.py",
    "counterfactuals": "views/counterfactuals.py",
    "fidelity": "views/fidelity.py",
    "training": "views/training.py",
    "byo": "views/bring_your_own.py",
    "downloads": "views/downloads.py",
}
