"""The order in which points are solved and which solved neighbour starts each
(:class:`Planner`).
"""

from __future__ import annotations

import numpy as np

from .store import PHASES


#: a point is started from a solved neighbour at most this far, in grid steps
NEIGHBOUR_RADIUS = 1.5


# --------------------------------------------------------------------------------------
# choosing the next point
# --------------------------------------------------------------------------------------
class Planner:
    """The order of the points and their neighbours.

    With continuation, the next point is one with a solved neighbour (per phase: the
    nearest point whose phase converged, within NEIGHBOUR_RADIUS grid steps), those with
    a neighbour for both phases and the nearest neighbours first; when no pending point
    has one, the pending point nearest to the configuration's own gait, from scratch.
    Without continuation, nearest to the configuration's gait first.
    """

    def __init__(self, pending, scales, origin, continuation: bool):
        self.pending = list(pending)
        self.scales = np.asarray(scales, dtype=float)
        self.origin = np.asarray(origin, dtype=float)
        self.continuation = continuation
        self.seeds = {n: {} for n in PHASES}  # phase -> id -> (coords, seed or loader)
        self.optimized = {}  # id -> (coords, optimized transition values or loader)
        self.waiting = {}  # id -> (point, its first output, its neighbour ids, the neighbours tried)

    def _coords(self, values) -> np.ndarray:
        return np.asarray(values, dtype=float) / self.scales

    def add(self, pid: str, values, phase: str, seed) -> None:
        """A converged phase that may start its neighbours (``seed`` a PhaseResult or a
        callable returning one or None)."""
        self.seeds[phase][pid] = (self._coords(values), seed)

    def add_optimized(self, pid: str, values, optimized) -> None:
        """A point whose transition optimization converged: its optimized values (name ->
        value, or a callable returning them or None) may start its neighbours' searches."""
        self.optimized[pid] = (self._coords(values), optimized)

    def optimized_start(self, p, tried=()):
        """(values, id) of the nearest point within NEIGHBOUR_RADIUS whose optimization
        converged, other than those ``tried``, or (None, "")."""
        c = self._coords(p.values)
        near = sorted((float(np.linalg.norm(cc - c)), pid) for pid, (cc, _) in self.optimized.items()
                      if pid not in tried)
        for d, pid in near:
            if d > NEIGHBOUR_RADIUS:
                break
            v = _loaded(self.optimized, pid)
            if v is not None:
                return v, pid
        return None, ""

    def wait_for_optimum(self, p, first: dict, ids, tried=()) -> None:
        """A point whose transition optimization had no walkable start: its search is started
        again (:meth:`next_retry`) once a point within NEIGHBOUR_RADIUS that it has not tried
        has converged.  ``first``: its solve's output, whose phases its row keeps."""
        self.waiting[p.id] = (p, first, ids, tuple(tried))

    def next_retry(self):
        """(point, first output, neighbour ids, optimized values, their point's id, tried) of a
        waiting point that now has an optimized neighbour it has not tried, or None."""
        for pid, (p, first, ids, tried) in list(self.waiting.items()):
            values, nid = self.optimized_start(p, tried)
            if values is not None:
                del self.waiting[pid]
                return p, first, ids, values, nid, tried + (nid,)
        return None

    def _nearest(self, phase, c):
        best = None
        for pid, (cc, _) in self.seeds[phase].items():
            d = float(np.linalg.norm(cc - c))
            if d <= NEIGHBOUR_RADIUS and (best is None or d < best[0]):
                best = (d, pid)
        return best

    def _seed(self, phase, pid):
        return _loaded(self.seeds[phase], pid)

    def next(self):
        """(point, seeds, neighbour ids) of the next point to solve, or None."""
        if not self.pending:
            return None
        origin = self._coords(self.origin)

        def to_origin(p):
            return float(np.linalg.norm(self._coords(p.values) - origin))

        while True:
            best, choice = None, None
            if self.continuation:
                for p in self.pending:
                    c = self._coords(p.values)
                    near = [self._nearest(ph, c) for ph in PHASES]
                    found = [n for n in near if n is not None]
                    if not found:
                        continue
                    key = (len(PHASES) - len(found), max(n[0] for n in found), to_origin(p))
                    if best is None or key < best:
                        best, choice = key, (p, near)
            if choice is None:
                p = min(self.pending, key=to_origin)
                self.pending.remove(p)
                return p, (None,) * len(PHASES), ("",) * len(PHASES)
            p, near = choice
            seeds, ids, stale = [], [], False
            for ph, n in zip(PHASES, near):
                s = self._seed(ph, n[1]) if n is not None else None
                if n is not None and s is None:
                    stale = True  # a neighbour whose file could not be read: choose again
                seeds.append(s)
                ids.append(n[1] if s is not None else "")
            if stale:
                continue
            self.pending.remove(p)
            return p, tuple(seeds), tuple(ids)


def _loaded(table: dict, pid: str):
    """The value ``table[pid]`` holds beside its coordinates, loaded if it is a loader (then
    kept); a loader that gives None (a file that cannot be read) is dropped, and None returned."""
    coords, v = table[pid]
    if callable(v):
        v = v()
        if v is None:
            del table[pid]
            return None
        table[pid] = (coords, v)
    return v
