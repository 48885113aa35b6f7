"""Progress: a running job's :class:`Progress` snapshot, and the one :class:`ProgressDisplay` that
``pointmill run``, the demo, ``pointmill catalog scan`` and ``Job.wait(progress=True)`` print with."""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass


@dataclass
class Progress:
    """A snapshot of a running job, handed to the ``progress`` callable."""

    state: str
    total: int | None
    done: int  # complete: computed now, empty, or already done before this run
    failed: int
    running: int
    retrying: int
    skipped: int
    points: int
    elapsed: float
    points_per_s: float
    chunks_per_s: float
    eta_s: float | None

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def final(self) -> bool:
        from .machine import JobState

        return JobState(self.state).terminal

    def line(self) -> str:
        total = "?" if self.total is None else str(self.total)
        pct = f" {100.0 * (self.done + self.failed) / self.total:5.1f}%" if self.total else ""
        eta = "--:--" if self.eta_s is None else hms(self.eta_s)
        fail = f", {self.failed} failed" if self.failed else ""
        retry = f", {self.retrying} retrying" if self.retrying else ""
        return (f"chunks {self.done}/{total}{pct}{fail}{retry} | {self.points_per_s / 1e6:6.2f} Mpts/s"
                f" | elapsed {hms(self.elapsed)} | left {eta}")


def hms(s: float) -> str:
    """Seconds as ``MM:SS``, or ``H:MM:SS`` from an hour on."""
    s = int(round(max(0.0, s)))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class ProgressDisplay:
    """One progress line on ``stream`` (default: the current ``sys.stderr``).

    On a terminal the line is rewritten in place; elsewhere (logs, CI) a line is printed at most
    every ``interval`` seconds, never twice the same, and the final one always. Call it with a
    job's :class:`Progress`, give :meth:`counter` to a scan, or :meth:`show` any text.
    """

    def __init__(self, stream=None, interval: float = 5.0, width: int = 100):
        self._stream = stream
        self.interval = interval
        self.width = width
        self._last_t = -1e18
        self._last = None
        self._open = False  # a line rewritten in place that still needs its newline

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    @property
    def tty(self) -> bool:
        s = self.stream
        return hasattr(s, "isatty") and s.isatty()

    def show(self, text: str, final: bool = False) -> None:
        out = self.stream
        now = time.monotonic()
        if self.tty:
            out.write("\r" + text.ljust(self.width) + ("\n" if final else ""))
            self._open = not final
        elif (final or now - self._last_t >= self.interval) and text != self._last:
            self._last_t = now
            self._last = text
            out.write(text + "\n")
        else:
            return
        out.flush()

    def __call__(self, p: Progress) -> None:
        self.show(p.line(), final=p.final)

    def counter(self, verb: str = "scanned", noun: str = "files"):
        """A ``progress(done, total)`` callback: ``scanned 120/400 files (35 files/s)``."""
        t0 = time.monotonic()

        def update(done: int, total: int) -> None:
            rate = done / max(time.monotonic() - t0, 1e-9)
            self.show(f"{verb} {done}/{total} {noun} ({rate:.0f} {noun}/s)", final=done >= total)

        return update

    def close(self) -> None:
        """End a line left open on a terminal."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
