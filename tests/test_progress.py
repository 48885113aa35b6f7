"""The one progress display: a job's progress, a scan's counter and the client's bar all print
through ProgressDisplay (in place on a terminal, throttled lines elsewhere, the last always)."""
from __future__ import annotations

import io

from pointmill.service.progress import Progress, ProgressDisplay


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_scan_counter_throttles_lines_but_always_prints_the_last():
    buf = io.StringIO()
    count = ProgressDisplay(buf, interval=3600.0).counter("scanned", "files")
    for done in range(1, 101):
        count(done, 100)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("scanned 1/100 files (") and lines[1].startswith("scanned 100/100 files")


def test_on_a_terminal_the_line_is_rewritten_in_place_and_ended_once():
    buf = Tty()
    d = ProgressDisplay(buf, interval=3600.0, width=20)
    d(Progress("running", 4, 1, 0, 1, 0, 0, 10, 1.0, 10.0, 1.0, 3.0))
    d(Progress("succeeded", 4, 4, 0, 0, 0, 0, 40, 2.0, 20.0, 2.0, 0.0))
    d.close()
    out = buf.getvalue()
    assert out.count("\r") == 2 and out.endswith("\n") and out.count("\n") == 1
    assert "chunks 4/4 100.0%" in out


def test_identical_lines_are_not_repeated_in_logs():
    buf = io.StringIO()
    d = ProgressDisplay(buf, interval=0.0)
    for _ in range(3):
        d.show("waiting")
    d.show("done", final=True)
    assert buf.getvalue().splitlines() == ["waiting", "done"]
