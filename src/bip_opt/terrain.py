"""Exclusion zones of the swing foot: the clearance curve (27) and obstacles on the ground.

A zone is a curve Y = f(X) on the ground of a single support (phase frame, m) that the
swing foot's sole points must stay above, penalized like the clearance curve (psi_S,
eq. 36; docs/ocp.md, "Obstacles"):

* ``"bell"``: the paper's fourth-order bell (27), f = h (1 - u^2)^2 on (a, b),
  u = (2X - a - b) / (b - a); the clearance curve is one, and so may an obstacle be.  An
  obstacle's bell may have a margin m: its zone is then the bell on (a - m, b + m), h + m
  high, which lies above the bell itself everywhere.
  Between two ground levels (a stair's single supports) the bell rides on a ramp:
  f = y0 + (y1 - y0) (3 s^2 - 2 s^3) + h (1 - u^2)^2, s = (X - a) / (b - a) in [0, 1],
  y0 left of a and y1 right of b (C^1).
* ``"box"``: a rectangle [a, b] x [0, h] kept clear with a margin m: the rectangle
  R = [a - m, b + m] x [0, h + m] is the zone proper, f = h + m over it, and C^1
  shoulders f = (h + m) (1 - u^2)^2 of width m outside it (u from 0 at R's side to 1),
  so that the penalty is smooth where a sole point meets R's side.
* ``"ledge"``: a stair's edge at X = e (a = b = e) between the ground level y0 on its
  left and y1 on its right: f = y0 then y1, joined on the low side by a C^1 shoulder of
  width m, f = y_lo + (y_hi - y_lo) (1 - u^2)^2 (u from 0 at the edge to 1 a margin
  away).  A swing foot lands on the high side's tread (a step up) or starts from it (the
  rear foot after a step down), so there is no margin on top of it; the edge's corner
  (e, y_hi + m) is kept under the sole line.

Three sole points on a straight sole do not keep a curve or a rectangle below the sole
*between* them (a chord over a cap).  An obstacle's zone (``corners=True``) therefore
also keeps its top corners -- R's two top corners, or the bell's apex -- below the line
from the heel A6 to the tip B6 wherever the sole spans them.  For a rectangle the two
conditions together are exact: a straight sole segment whose ends are above R's top
where they lie over R, and which passes above R's top corners where it spans them,
does not enter R.  Where a corner enters the sole's span it does so at a sole end,
where its own condition is weighted to vanish (:func:`sole_line_gap`), so the penalty is
continuous with its first derivative.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

SHAPES = ("bell", "box", "ledge")


@dataclass(frozen=True)
class Zone:
    """One exclusion zone on the ground of a single support (phase frame; m).

    Attributes
    ----------
    shape : {"bell", "box", "ledge"}
    a, b : float
        The bell's feet, or the box's sides (m), a < b; a ledge's edge, a = b.
    height : float
        h (m).
    margin : float
        Box: the margin m > 0 around it (m); bell: 0.
    corners : bool
        Keep the zone's top corners under the sole line too (obstacles; not the
        paper's clearance curve, which is its three points only).
    """

    shape: str
    a: float
    b: float
    height: float
    margin: float = 0.0
    corners: bool = False
    #: what it is, for reports ("obstacle[0]", "obstacle[0] (one step back)")
    label: str = ""
    #: the unit of its violation in psi_S (m); None: the piece's clearance unit
    unit: float | None = None
    #: the ground's levels left and right (m): a bell's ramp, a ledge's two sides
    y0: float = 0.0
    y1: float = 0.0

    @property
    def high(self) -> float:
        """A ledge's higher ground level (m)."""
        return max(self.y0, self.y1)

    @property
    def top(self) -> float:
        """The zone's height (m): h + m for a box or a bell, the high level for a ledge."""
        if self.shape == "ledge":
            return self.high
        return self.height + self.margin

    @property
    def support(self) -> tuple[float, float]:
        """Where f > 0 (m): (a - m, b + m) of a bell; (a - 2m, b + 2m) of a box (R and its
        shoulders); where a ledge's f is neither of its levels, its shoulder."""
        if self.shape == "box":
            return self.a - 2.0 * self.margin, self.b + 2.0 * self.margin
        if self.shape == "ledge":
            return (self.a - self.margin, self.a) if self.y1 > self.y0 else (self.a, self.a + self.margin)
        return self.a - self.margin, self.b + self.margin

    def shifted(self, dx: float, label: str | None = None, dy: float = 0.0) -> "Zone":
        """The same zone moved by ``dx`` along X and its ground levels by ``dy`` (m)."""
        return Zone(self.shape, self.a + dx, self.b + dx, self.height, self.margin, self.corners,
                    self.label if label is None else label, self.unit, self.y0 + dy, self.y1 + dy)

    def corner_points(self) -> tuple:
        """(X, Y) of the points kept under the sole line (m): R's top corners or the bell's
        apex; () without ``corners``."""
        if not self.corners:
            return ()
        if self.shape == "box":
            return ((self.a - self.margin, self.top), (self.b + self.margin, self.top))
        if self.shape == "ledge":
            return ((self.a, self.high + self.margin),)
        return ((0.5 * (self.a + self.b), self.top),)

    def unit_or(self, default: float) -> float:
        """The unit of this zone's violation (m): its own, else ``default``."""
        return default if self.unit is None else self.unit

    def profile(self, X):
        """f(X) and df/dX (arrays like X; complex-safe: branches on the real part)."""
        X = np.asarray(X)
        if self.shape == "bell":  # grown by its margin, if any: the bell on (a - m, b + m), h + m high
            a, b, h = self.a - self.margin, self.b + self.margin, self.height + self.margin
            inside = (X.real > a) & (X.real < b)
            den = (0.5 * (b - a)) ** 2
            s = (X - a) * (b - X) / den
            ds = (a + b - 2 * X) / den
            f, df = np.where(inside, h * s * s, 0.0), np.where(inside, 2 * h * s * ds, 0.0)
            if self.y0 == self.y1:
                return (f + self.y0 if self.y0 else f), df
            r = np.where(X.real <= a, 0.0, np.where(X.real >= b, 1.0, (X - a) / (b - a)))
            dr = np.where(inside, 1.0 / (b - a), 0.0)
            dy = self.y1 - self.y0
            return f + self.y0 + dy * r * r * (3 - 2 * r), df + dy * 6 * r * (1 - r) * dr
        if self.shape == "ledge":
            e, m = self.a, self.margin
            lo, hi = min(self.y0, self.y1), self.high
            up = self.y1 > self.y0  # the low side is the left one
            u = ((e - X) if up else (X - e)) / m
            du = (-1.0 if up else 1.0) / m
            near = (X.real > e - m) & (X.real < e) if up else (X.real > e) & (X.real < e + m)
            high_side = (X.real >= e) if up else (X.real <= e)
            g = lo + (hi - lo) * (1 - u * u) ** 2
            dg = (hi - lo) * (-4 * u * (1 - u * u)) * du
            f = np.where(high_side, hi, np.where(near, g, lo))
            return f + 0.0 * X, np.where(near, dg, 0.0) + 0.0 * X
        m, H = self.margin, self.top
        lo, hi = self.a - m, self.b + m  # R's sides
        u_l = (lo - X) / m  # 0 at R's left side, 1 a margin further out
        u_r = (X - hi) / m
        left = (X.real > lo - m) & (X.real < lo)
        right = (X.real > hi) & (X.real < hi + m)
        flat = (X.real >= lo) & (X.real <= hi)
        g_l, g_r = (1 - u_l * u_l) ** 2, (1 - u_r * u_r) ** 2
        dg_l = 4 * u_l * (1 - u_l * u_l) / m  # d/dX: du_l/dX = -1/m
        dg_r = -4 * u_r * (1 - u_r * u_r) / m
        f = np.where(flat, H, np.where(left, H * g_l, np.where(right, H * g_r, 0.0)))
        df = np.where(left, H * dg_l, np.where(right, H * dg_r, 0.0))
        return f + 0.0 * X, df + 0.0 * X

    def profile_casadi(self, ca, X):
        """f(X) as a CasADi expression (the direct stage's NLP, :mod:`bip_opt.gait.nlp`)."""
        if self.shape == "bell":
            a, b, h = self.a - self.margin, self.b + self.margin, self.height + self.margin
            s = (X - a) * (b - X) / (0.5 * (b - a)) ** 2
            f = ca.if_else(ca.logic_and(X > a, X < b), h * s * s, 0)
            if self.y0 == self.y1:
                return f + self.y0 if self.y0 else f
            r = ca.fmin(ca.fmax((X - a) / (b - a), 0), 1)
            return f + self.y0 + (self.y1 - self.y0) * r * r * (3 - 2 * r)
        if self.shape == "ledge":
            e, m = self.a, self.margin
            lo, hi = min(self.y0, self.y1), self.high
            if self.y1 > self.y0:
                u = (e - X) / m
                return ca.if_else(X >= e, hi, ca.if_else(X > e - m, lo + (hi - lo) * (1 - u * u) ** 2, lo))
            u = (X - e) / m
            return ca.if_else(X <= e, hi, ca.if_else(X < e + m, lo + (hi - lo) * (1 - u * u) ** 2, lo))
        m, H = self.margin, self.top
        lo, hi = self.a - m, self.b + m
        u_l, u_r = (lo - X) / m, (X - hi) / m
        left = ca.if_else(ca.logic_and(X > lo - m, X < lo), H * (1 - u_l * u_l) ** 2, 0)
        right = ca.if_else(ca.logic_and(X > hi, X < hi + m), H * (1 - u_r * u_r) ** 2, 0)
        return ca.if_else(ca.logic_and(X >= lo, X <= hi), H, left + right)

    def sole_clearance(self, heel, tip, samples: int = 41) -> np.ndarray:
        """The least height (m) of a straight sole from ``heel`` to ``tip`` ((..., 2) arrays
        of positions; one result per leading index) above the obstacle itself -- the box
        [a, b] x [0, h], or the bell -- where the sole lies over it; +inf where it does
        not.  Negative: the sole cuts the obstacle.  A ledge's obstacle is its edge: the
        stair's block within the margin of the edge and the edge itself under the sole
        line; farther on, its tread is ground, landed on, and held like level ground (the
        clearance curve's penalty and ``max_clearance_violation_m``).

        The sole is sampled at ``samples`` points, and the box's sides are evaluated on
        the sole's line exactly wherever the sole spans them."""
        heel, tip = np.asarray(heel, dtype=float), np.asarray(tip, dtype=float)
        s = np.linspace(0.0, 1.0, samples)
        P = heel[..., None, :] + s[:, None] * (tip - heel)[..., None, :]  # (..., samples, 2)
        X, Y = P[..., 0], P[..., 1]
        if self.shape == "bell":  # the bell itself, not grown by the margin
            f, _ = dataclasses.replace(self, margin=0.0).profile(X)
            over = (X > self.a) & (X < self.b)
            gap = np.where(over, Y - f, np.inf)
        elif self.shape == "ledge":  # the stair's edge: the block a margin from it, and the corner
            e, m = self.a, self.margin
            over = ((X >= e) & (X <= e + m)) if self.y1 > self.y0 else ((X <= e) & (X >= e - m))
            gap = np.where(over, Y - self.high, np.inf)
            dx = tip[..., 0] - heel[..., 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (self.a - heel[..., 0]) / dx
            y = heel[..., 1] + t * (tip[..., 1] - heel[..., 1])
            spans = (dx > 0) & (t >= 0) & (t <= 1)
            gap = np.concatenate([gap, np.where(spans, y - self.high, np.inf)[..., None]], axis=-1)
        else:
            over = (X >= self.a) & (X <= self.b)
            gap = np.where(over, Y - self.height, np.inf)
            dx = tip[..., 0] - heel[..., 0]
            for xc in (self.a, self.b):
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (xc - heel[..., 0]) / dx
                y = heel[..., 1] + t * (tip[..., 1] - heel[..., 1])
                spans = (dx > 0) & (t >= 0) & (t <= 1)
                gap = np.concatenate([gap, np.where(spans, y - self.height, np.inf)[..., None]], axis=-1)
        return np.min(gap, axis=-1)

    def to_dict(self) -> dict:
        return {"shape": self.shape, "a_m": self.a, "b_m": self.b, "height_m": self.height,
                "margin_m": self.margin, "corners": self.corners, "label": self.label,
                "penalty_unit_m": self.unit, "levels_m": [self.y0, self.y1]}


def ground_height(zones, X) -> float:
    """The ground's height (m) at X under a single support's ``zones``: the level of the
    ledges' steps at X (the first ledge's left level, then each edge at or behind X
    passed), 0 without ledges (level ground)."""
    ledges = sorted((z for z in zones if z.shape == "ledge"), key=lambda z: z.a)
    if not ledges:
        return 0.0
    y = ledges[0].y0
    for z in ledges:
        if float(np.real(X)) >= z.a:
            y = z.y1
    return float(y)


def sole_line_gap(corner, heel, tip, d_heel, d_tip):
    """How far a corner lies above the sole line (its violation, m) and its derivative.

    Parameters
    ----------
    corner : (float, float)
        (X_c, Y_c) of the corner (m).
    heel, tip : ndarray, shape (K, 2)
        A6 and B6 at K nodes (m; complex-safe).
    d_heel, d_tip : ndarray, shape (K, 2, n)
        Their Jacobians in the piece's coordinates.

    Returns
    -------
    v : ndarray, shape (K,)
        4 t (1 - t) (Y_c - y(X_c)), y the sole line's height at X_c, where the sole
        spans X_c (0 < t < 1, t = (X_c - X_A) / (X_B - X_A)), else 0 (m).  The weight
        4 t (1 - t) > 0 leaves the condition v <= 0 what it is, and makes v vanish where
        the corner enters or leaves the span at a sole end: the penalty v^2 is then
        continuous with its first derivative (the sole end's own condition holds there).
    dv_dq : ndarray, shape (K, n)
    """
    xc, yc = corner
    dx = tip[:, 0] - heel[:, 0]
    ok = dx.real > 1e-9
    dx = np.where(ok, dx, 1.0)
    t = (xc - heel[:, 0]) / dx
    spans = ok & (t.real > 0.0) & (t.real < 1.0)
    slope = (tip[:, 1] - heel[:, 1]) / dx
    y = heel[:, 1] + t * (tip[:, 1] - heel[:, 1])
    w0, w1 = (1 - t)[:, None], t[:, None]
    dx_P = w0 * d_heel[:, 0] + w1 * d_tip[:, 0]  # d/dq of the sole point above X_c, t held
    dy = w0 * d_heel[:, 1] + w1 * d_tip[:, 1] - slope[:, None] * dx_P
    dt = -dx_P / dx[:, None]
    g = yc - y
    w = 4 * t * (1 - t)
    dv = w[:, None] * (-dy) + g[:, None] * (4 * (1 - 2 * t))[:, None] * dt
    return np.where(spans, w * g, 0.0), np.where(spans[:, None], dv, 0.0)


def sole_line_gap_casadi(ca, corner, heel, tip):
    """:func:`sole_line_gap`'s violation as a CasADi expression of (X_A, Y_A), (X_B, Y_B)."""
    xc, yc = corner
    dx = tip[0] - heel[0]
    t = (xc - heel[0]) / ca.fmax(dx, 1e-9)
    y = heel[1] + t * (tip[1] - heel[1])
    spans = ca.logic_and(ca.logic_and(dx > 1e-9, t > 0), t < 1)
    return ca.if_else(spans, 4 * t * (1 - t) * (yc - y), 0)
