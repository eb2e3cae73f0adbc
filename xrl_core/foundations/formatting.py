"""Numbers as people read them: how the pages, reports, captions and stills all write a score."""

from __future__ import annotations


def fmt_score(value: float) -> str:
    """A score (I, I_tau, R, ΔQ) for people: four significant digits, as the data grids show them, with
    thousands written out ("39,170" and "13,110", not "3.917e+04" and "1.311e+04")."""
    v = float(value)
    return f"{float(f'{v:.4g}'):,.0f}" if 1e3 <= abs(v) < 1e15 else f"{v:.4g}"
