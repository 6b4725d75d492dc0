"""What a phase is (:class:`PhaseSpec`) and what it is made of: its pieces (the single
support; the double support's heel rocker and foot flat) with their control sets, end
states and landing condition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...model import BipModel
from ...planar import PlanarChain
from ...pmp import Piece, PieceSpec
from ...terrain import Zone
from ..transitions import TransitionState

if TYPE_CHECKING:  # annotations only: no import at run time
    from ..config import GaitConfig


@dataclass
class PhaseSpec:
    """What a phase is: kind, times, end states and contact geometry."""

    name: str
    kind: str
    t0: float
    duration: float
    start: TransitionState
    end: TransitionState
    heel_x: float = 0.0
    heel_rocker: float = 0.0
    origin_x: float = 0.0
    #: DSP: the front heel's height (m), the ground's under the front foot (a stair's rise)
    heel_y: float = 0.0
    #: the height of the phase frame's origin above the walk's first ground (m)
    origin_y: float = 0.0
    #: SSP: the ground's height (m) at the swing foot's lift-off and landing points, phase
    #: frame; the clearance curve (27) rides on a smooth ramp between them
    levels: tuple = (0.0, 0.0)
    #: SSP: abscissae (a, b) of the clearance curve (27), from the swing foot's lift-off
    #: point to its landing point, in the phase frame (m)
    curve: tuple | None = None
    #: SSP: the obstacles its swing foot passes over (:class:`bip_opt.terrain.Zone`, phase frame)
    obstacles: tuple = ()

    @property
    def on_stair(self) -> bool:
        """Whether its feet stand on two ground levels (a stair's phases)."""
        return self.heel_y != 0.0 or tuple(self.levels) != (0.0, 0.0)


def piece_spec(bip: BipModel, cfg: GaitConfig, kind: str, nh: int = 0, heel_x: float = 0.0, curve=None,
               obstacles=(), heel_y: float = 0.0, levels=(0.0, 0.0)) -> PieceSpec:
    """The numbers of one piece, read from the configuration; a single support's zones
    are its clearance curve (27) on ``curve`` (on the ramp between the ground's
    ``levels`` at its ends) and its ``obstacles``."""
    g, lim, w = cfg.gait, cfg.limits, cfg.weights
    h = cfg.clearance.height_m
    curves = ()
    if kind == "ssp":
        y0, y1 = (float(v) for v in levels)
        curves = ((Zone("bell", float(curve[0]), float(curve[1]), h, y0=y0, y1=y1),)
                  if curve is not None and (h > 0 or y0 != y1) else ())
        curves += tuple(obstacles)
    points = ("A6", "B6") + (("M6",) if cfg.clearance.mid_sole else ()) if curves else ()
    return PieceSpec(
        kind=kind, nh=nh, heel_x=heel_x, heel_y=heel_y, D_tau=w.D_tau, D_lambda=w.D_lambda, closure=cfg.solver.closure,
        friction=g.friction_coefficient, n_min=g.min_normal_force_N, torque_max=lim.torque_Nm,
        rear_knee_max=math.radians(lim.rear_knee_max_deg),
        front_knee_min=math.radians(lim.front_knee_min_deg),
        joint_unit=math.radians(w.joint_unit_deg), clearance_unit=1e-3 * w.clearance_unit_mm,
        closure_unit=1e-3 * w.closure_unit_mm, curves=curves, points=points,
    )


def piece_end_times(spec: PhaseSpec) -> np.ndarray:
    """The end times of the phase's pieces from its start (s): (duration,) of a single
    support, (heel rocker, duration) of a double support."""
    return np.array([spec.duration] if spec.kind == "ssp" else [spec.heel_rocker, spec.duration])


def make_pieces(bip: BipModel, cfg: GaitConfig, spec: PhaseSpec, chain: PlanarChain | None = None):
    """(pieces, breaks) of a phase: the single support, or heel rocker then foot flat."""
    chain = chain or PlanarChain(bip)
    if spec.kind == "ssp":
        L = cfg.gait.step_length_m
        curve = spec.curve or (-L, L - bip.foot.sole_length)
        pieces = [Piece(bip, chain, piece_spec(bip, cfg, "ssp", curve=curve, obstacles=spec.obstacles,
                                                levels=spec.levels))]
        return pieces, np.r_[0.0, piece_end_times(spec)]
    pieces = [Piece(bip, chain, piece_spec(bip, cfg, "dsp", nh, spec.heel_x, heel_y=spec.heel_y)) for nh in (2, 3)]
    return pieces, np.r_[0.0, piece_end_times(spec)]


def pieces_and_ends(bip: BipModel, cfg, spec: PhaseSpec, chain: PlanarChain | None = None) -> tuple:
    """(pieces, breaks, x0, x1) of a phase: :func:`make_pieces` and its end states (q, p)."""
    pieces, breaks = make_pieces(bip, cfg, spec, chain)
    dyn = phase_dynamics(bip, spec.kind)
    return pieces, breaks, spec.start.phase_x(dyn), spec.end.phase_x(dyn)


def lands_flat(cfg, spec) -> bool:
    """With the exact closure the foot lands flat and at rest at the heel-rocker switch."""
    return spec.kind == "dsp" and cfg.solver.closure == "exact"


def phase_dynamics(bip, kind):
    from ...constraints import Closure
    from ...dynamics import HamiltonianDynamics

    return HamiltonianDynamics(bip, kind, Closure(bip, 0.0, 3) if kind == "dsp" else None)
