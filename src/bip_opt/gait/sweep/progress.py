"""The sweep's counts as points finish (:class:`SweepProgress`) and their one-line terminal
display (:class:`ProgressDisplay`).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass


# --------------------------------------------------------------------------------------
# progress
# --------------------------------------------------------------------------------------
@dataclass
class SweepProgress:
    """State of a sweep for a progress display.

    Attributes
    ----------
    total : int
        Points of the grid.
    done : int
        Points of the grid with a row (skipped ones from a previous run included).
    converged, failed, infeasible : int
        Among them (failed: not converged or error).
    skipped : int
        Rows found from a previous run.
    running : int
        Points being solved.
    elapsed_s : float
        Since the start of this run (s).
    remaining_s : float or None
        Estimate (s): the points still to solve (those in flight included) times the mean
        time per point so far, over the number of workers.
    last : dict or None
        The row of the point that just finished, or None (a periodic update).
    """

    total: int
    done: int = 0
    converged: int = 0
    failed: int = 0
    infeasible: int = 0
    skipped: int = 0
    running: int = 0
    elapsed_s: float = 0.0
    remaining_s: float | None = None
    last: dict | None = None


def _clock(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressDisplay:
    """Progress of a sweep on a stream: a bar redrawn in place on a terminal, else one line
    per finished point (for logs and CI)."""

    WIDTH = 24

    def __init__(self, stream=None, tty: bool | None = None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._drawn = False

    def counters(self, s: SweepProgress) -> str:
        return (f"{s.done}/{s.total} points | {s.converged} converged, {s.failed} failed, "
                f"{s.infeasible} infeasible | {s.running} running | {_clock(s.elapsed_s)} elapsed, "
                f"~{_clock(s.remaining_s)} left")

    def __call__(self, s: SweepProgress) -> None:
        if self.tty:
            if s.last is not None and s.last["status"] in ("not converged", "error"):
                self._line(f"{s.last['id']}: {s.last['status']}: {s.last['message'][:200]}")
            filled = int(self.WIDTH * s.done / max(s.total, 1))
            bar = "#" * filled + "-" * (self.WIDTH - filled)
            self.stream.write(f"\r\x1b[2Ksweep [{bar}] {self.counters(s)}")
            self._drawn = True
            self.stream.flush()
        elif s.last is not None:
            r = s.last
            what = r["status"]
            if r["status"] == "converged":
                what += f", E = {r['step_energy_J']:.1f} J, {r['steady_power_W']:.0f} W"
            elif r["message"]:
                what += f": {r['message'][:200]}"
            where = f" ({r['worker']}, {r['solve_seconds']:.1f} s)" if r.get("worker") else ""
            self.stream.write(f"[{s.elapsed_s:7.1f} s] {r['id']}: {what}{where} | {self.counters(s)}\n")
            self.stream.flush()

    def _line(self, text):
        self.stream.write(("\r\x1b[2K" if self._drawn else "") + text + "\n")

    def close(self):
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
