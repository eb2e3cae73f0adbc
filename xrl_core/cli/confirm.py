"""Heavy jobs say what they will cost before they start, and above a threshold ask first (``--yes``)."""

from __future__ import annotations

import sys

from xrl_core.counterfactuals.job_cost import CONFIRM_ABOVE_S, duration
from xrl_core.foundations.errors import XRLError

PRINT_ABOVE_S = 10.0  # estimates shorter than this are not worth a line


class NotStarted(XRLError):
    """The user declined a heavy job at the prompt, or could not be asked."""


def add_yes_option(p) -> None:
    p.add_argument("--yes", action="store_true",
                   help=f"start a job estimated above {duration(CONFIRM_ABOVE_S)} without asking (needed where stdin"
                        " is not a terminal: a script, a pipe, CI)")


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed, or replaced by a test's capture
        return False


def confirm_job(args, estimate) -> None:
    """Print ``estimate`` (a :class:`xrl_core.counterfactuals.job_cost.JobEstimate`, or None) on stderr; above the threshold,
    ask on a terminal and refuse, in one line naming ``--yes``, where stdin is not one."""
    if estimate is None or estimate.seconds < PRINT_ABOVE_S:
        return
    heavy = estimate.seconds > CONFIRM_ABOVE_S
    if heavy and not getattr(args, "yes", False) and not _is_terminal(sys.stdin):
        more = f", or ask for less: {estimate.smaller}" if estimate.smaller else ""
        raise NotStarted(f"not started: {estimate.what} would take about {duration(estimate.seconds)} (over"
                         f" {duration(CONFIRM_ABOVE_S)}); add --yes to start it without asking{more}")
    print(f"estimated time: {estimate.text}", file=sys.stderr)
    if not heavy or getattr(args, "yes", False):
        return
    sys.stderr.write(f"This is over {duration(CONFIRM_ABOVE_S)}. Start it? [y/N] ")
    sys.stderr.flush()
    answer = sys.stdin.readline().strip().lower()
    if answer not in ("y", "yes"):
        raise NotStarted("not started (declined at the prompt); --yes starts it without asking")
