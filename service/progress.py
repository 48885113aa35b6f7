"""Progress: a running job's :class:`Progress` snapshot, and the one :class:`ProgressDisplay` that
``pointmill run``, the demo, ``pointmill catalog scan`` and ``Job.wait(progress=True)`` print with."""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field


# chunk stages in the order a chunk goes through them (workers.pipeline reports each as it starts,
# by its type; a stage type not named here, a registered one of a user's, counts as just started)
STAGES = ("read", "noise", "ground", "dsm", "dtm", "chm", "morphology", "write")
# share of a chunk's time spent before each stage starts, until measured chunks say otherwise
DEFAULT_STAGE_START = {"read": 0.0, "noise": 0.15, "ground": 0.45, "dsm": 0.6, "dtm": 0.65, "chm": 0.8, "morphology": 0.85,
                       "write": 0.95}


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
    stages: dict[str, int] = field(default_factory=dict)  # running chunks by the stage they are in
    points_read: int = 0  # read so far by this run's chunks, buffers included (done and running)
    fraction: float | None = None  # of the job's work done, running chunks counted by their stage

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def final(self) -> bool:
        from .machine import JobState

        return JobState(self.state).terminal

    @property
    def done_fraction(self) -> float | None:
        """Fraction of the job done: running chunks' stages counted when known, else whole chunks."""
        if self.fraction is not None:
            return self.fraction
        if not self.total:
            return None
        return (self.done + self.failed) / self.total

    def line(self) -> str:
        total = "?" if self.total is None else str(self.total)
        f = self.done_fraction
        pct = f" {100.0 * f:5.1f}%" if f is not None else ""
        eta = "--:--" if self.eta_s is None else hms(self.eta_s)
        fail = f", {self.failed} failed" if self.failed else ""
        retry = f", {self.retrying} retrying" if self.retrying else ""
        running = ""
        if self.stages:
            running = " | running: " + ", ".join((f"{n}× " if n > 1 else "") + s for s, n in sorted(
                self.stages.items(), key=lambda kv: STAGES.index(kv[0]) if kv[0] in STAGES else 99))
        read = f" | {self.points_read / 1e6:.1f} M points read" if self.points_read else ""
        rate = f" | {mpts(self.points_per_s):>6} Mpts/s" if self.points else ""
        return (f"chunks {self.done}/{total}{pct}{fail}{retry}{running}{read}{rate} | "
                f"elapsed {hms(self.elapsed)} | left {eta}")


def stage_fractions(timings: dict[str, float] | None) -> dict[str, float]:
    """Share of a chunk's time before each stage starts: from ``timings`` (seconds per stage summed
    over finished chunks) when they hold any, else :data:`DEFAULT_STAGE_START`."""
    t = {k: float(v) for k, v in (timings or {}).items() if k in STAGES and isinstance(v, (int, float)) and v > 0}
    total = sum(t.values())
    if total <= 0:
        return dict(DEFAULT_STAGE_START)
    out, acc = {}, 0.0
    for s in STAGES:
        out[s] = acc / total
        acc += t.get(s, 0.0)
    return out


def hms(s: float) -> str:
    """Seconds as ``MM:SS``, or ``H:MM:SS`` from an hour on."""
    s = int(round(max(0.0, s)))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def mpts(rate: float) -> str:
    """Millions of points per second, to two decimals, or two significant digits below 0.1 (a small
    job's 0.0021, not 0.00)."""
    m = rate / 1e6
    return f"{m:.2f}" if m >= 0.1 or m == 0 else f"{m:.2g}"


class ProgressDisplay:
    """One progress line on ``stream`` (default: the current ``sys.stderr``).

    On a terminal the line is rewritten in place. Elsewhere (logs, CI) a line is printed at most
    every ``interval`` seconds and, for work with a known fraction done, only when it has crossed
    another ``step`` (5 % by default: about 20 lines per job); never twice the same, at least
    every ``heartbeat`` seconds while something changes, and the final line always. Call it with a job's :class:`Progress`,
    give :meth:`counter` to a scan, or :meth:`show` any text.
    """

    def __init__(self, stream=None, interval: float = 5.0, width: int = 100, step: float = 0.05,
                 heartbeat: float = 300.0):
        self._stream = stream
        self.interval = interval
        self.width = width
        self.step = step
        self.heartbeat = heartbeat
        self._last_t = -1e18
        self._last = None
        self._last_step = -1
        self._open = False  # a line rewritten in place that still needs its newline

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    @property
    def tty(self) -> bool:
        s = self.stream
        return hasattr(s, "isatty") and s.isatty()

    def show(self, text: str, final: bool = False, fraction: float | None = None) -> None:
        out = self.stream
        now = time.monotonic()
        if self.tty:
            out.write("\r" + text.ljust(self.width) + ("\n" if final else ""))
            self._open = not final
        elif text != self._last and self._due(now, final, fraction):
            self._last_t = now
            self._last = text
            out.write(text + "\n")
        else:
            return
        out.flush()

    def _due(self, now: float, final: bool, fraction: float | None) -> bool:
        k = int(max(0.0, min(1.0, fraction)) / self.step + 1e-9) if fraction is not None and self.step > 0 else None
        if not (final or now - self._last_t >= self.heartbeat):
            if now - self._last_t < self.interval or (k is not None and k <= self._last_step):
                return False
        if k is not None:
            self._last_step = max(self._last_step, k)
        return True

    def __call__(self, p: Progress) -> None:
        self.show(p.line(), final=p.final, fraction=p.done_fraction)

    def counter(self, verb: str = "scanned", noun: str = "files"):
        """A ``progress(done, total)`` callback: ``scanned 120/400 files (35 files/s)``."""
        t0 = time.monotonic()

        def update(done: int, total: int) -> None:
            rate = done / max(time.monotonic() - t0, 1e-9)
            self.show(f"{verb} {done}/{total} {noun} ({rate:.0f} {noun}/s)", final=done >= total,
                      fraction=done / total if total else None)

        return update

    def close(self) -> None:
        """End a line left open on a terminal."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
