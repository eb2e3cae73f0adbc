"""Progress bars into a log file or a pipe write a few lines, not one per redraw (issue 28)."""

import io
import sys
import time

from xrl_core.cli.common import progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def redraws(stream, monkeypatch, seconds: float = 1.5, updates: int = 150) -> int:
    monkeypatch.setattr(sys, "stderr", stream)
    with progress_bar(updates, "working", unit="step") as update:
        for i in range(1, updates + 1):
            time.sleep(seconds / updates)  # a real run's pace: a redraw is due every 0.1 s on a terminal
            update(i)
    return stream.getvalue().count("\r") + stream.getvalue().count("\n")


def test_a_log_file_gets_a_few_lines_a_terminal_its_redraws(monkeypatch):
    to_file = redraws(io.StringIO(), monkeypatch)
    to_terminal = redraws(Terminal(), monkeypatch)
    assert to_file <= 4, to_file  # the first draw, the closing one, and their line ends
    assert to_terminal >= 8, to_terminal  # still live where someone watches
