"""The maximum-principle system of a phase piece, batched over mesh nodes, with its
exact Jacobian (Sections 5-6; docs/ocp.md, docs/dynamics.md).

A phase is made of smooth pieces: the single support, or the double support's heel
rocker [t^t, t^t + eps] (closure C1, C2, contact (32)) and foot-flat part (C1..C3,
contact (33)).  At a node with state x = (q, p) and costate w = (w_q, w_p):

* the control maximizes H = w^T F(x, u) - L(x, u) over the admissible set: the
  pointwise QP  min 1/2 u^T D u - (B*^T w_p)^T u  over the torque box (28), the
  front-foot polytope (32)-(33) and the rear/stance-foot reactions
  r(x, u) = r0(x) + R(x) u kept unilateral (N >= N_min) and non-sliding (|T| <= f N),
  those rows elastic (exact L1 slack) so that the QP stays solvable at Newton trials;
* xdot = F(x, u*), and the adjoint  wdot = -(dF/dx)^T w + dL/dx + (dr/dx)^T rho,
  rho = E^T z the multipliers of the reaction rows (the mixed-constraint term).

Everything is written once, in closed form (:mod:`bip_opt.planar`), for a batch of
nodes at a time and with numpy operations only.  With the QP's active set held
fixed, the node function is analytic in (x, w), so its complex-step derivative is
the exact Jacobian (round-off only), second-order terms of H and the KKT
sensitivity of u* and of the multipliers included.

The node function is a pure function of (t, y) and the stage parameters: the QP is
solved exactly (KKT solve on the optimal active set, verified); a cache of the last
active set of each node only saves work, it cannot change a result.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .bvp import interval_index
from .control import PointwiseQP, kkt_on_active_set, solve_qp_batch
from .planar import PlanarChain
from .terrain import sole_line_gap
from .errors import ArgumentError

INF = np.inf
RHO_L1 = 1e6  # exact-penalty weight of the elastic reaction rows (per N)
SLACK_QUADRATIC = 1e-6  # keeps the QP Hessian positive definite
COMPLEX_STEP = 1e-30
PDAS_STEPS = 12  # primal-dual active-set corrections before falling back to ProxSuite


@dataclass(frozen=True)
class Tracking:
    """Homotopy term 1/2 kappa |x - x_ref(t)|^2_W added to L.

    Attributes
    ----------
    x_ref : callable
        t (s, shape (K,)) -> reference states, shape (K, nx).
    W : ndarray, shape (nx,)
        Weights (1 / unit^2).
    """

    x_ref: object
    W: np.ndarray


@dataclass(frozen=True)
class ClosureMultipliers:
    """Multiplier estimates nu(t) of the closure (method of multipliers, docs/ocp.md).

    The closure term of L becomes nu^T c + 1/2 r_h |c|^2 with c = C / unit, which the
    update nu <- nu + r_h c(q(t)) drives to c = 0 at a fixed, moderate r_h.  One table
    per piece (the pieces meet at a switch where nu may jump), piecewise linear in t.

    Attributes
    ----------
    breaks : ndarray
        Piece boundaries (s, phase time), as in :class:`PhaseProblem`.
    tables : tuple of (times, values)
        Per piece: node times (m_k,) and nu (m_k, nh_k), in the closure's penalty units.
    """

    breaks: np.ndarray
    tables: tuple

    def at(self, t, nh: int) -> np.ndarray:
        """nu at times t (K,) of one piece, shape (K, nh)."""
        t = np.asarray(t, dtype=float)
        k = int(interval_index(self.breaks, t[0]))
        times, values = self.tables[k]
        return np.stack([np.interp(t, times, values[:, i]) for i in range(nh)], axis=1)


@dataclass(frozen=True)
class StageParams:
    """Parameters of one homotopy stage (immutable).

    Attributes
    ----------
    label : str
    r_S, r_h : float
        Penalty factors of the state constraints and of the closure (eqs 38-39).
    kappa : float
        Weight of the tracking term (0: the true problem).
    contact : bool
        Whether the rear/stance-foot reaction rows are enforced.
    contact_weight : float
        Weight (per N) of the exact L1 penalty on their elastic slacks: above the
        rows' multipliers the rows hold exactly; lower values let them give way
        (a continuation from the free to the constrained problem).
    tracking : Tracking, optional
    closure_multipliers : ClosureMultipliers, optional
        Double support: the multiplier estimates of the closure (None: pure penalty).
    """

    label: str
    r_S: float
    r_h: float
    kappa: float = 0.0
    contact: bool = True
    contact_weight: float = RHO_L1
    tracking: Tracking | None = None
    closure_multipliers: ClosureMultipliers | None = None


@dataclass(frozen=True)
class PieceSpec:
    """The numbers one piece uses (SI units; angles in rad).

    Attributes
    ----------
    kind : {"ssp", "dsp"}
    nh : int
        Closure size: 0 (single support), 2 (heel rocker), 3 (foot flat).
    heel_x, heel_y : float
        Assigned position of the front heel (m), double support (heel_y: the ground's
        height under the front foot, 0 on level ground).
    D_tau, D_lambda : float
        Weights of 1/2 int u^T D u.
    friction, n_min : float
        f and N_min (N) of the contact rows.
    torque_max : float
        N m.
    rear_knee_max, front_knee_min : float
        rad, eq. (25).
    joint_unit, clearance_unit, closure_unit : float
        Penalty units (rad, m, m).
    curves : tuple of :class:`bip_opt.terrain.Zone`
        Single support: the exclusion zones the swing foot stays above (the clearance
        curve (27), obstacles), phase frame (m).
    points : tuple of str
        Swing-foot points kept above the zones.
    closure : {"penalty", "exact"}
        Double support: the closure penalized (psi_h, eq. 37, the paper's way), or held
        exactly by the acceleration-level equalities d2C/dt2 = 0, rows of the pointwise
        QP (docs/ocp.md).
    """

    kind: str
    nh: int = 0
    heel_x: float = 0.0
    heel_y: float = 0.0
    D_tau: float = 1.0
    D_lambda: float = 1.0
    friction: float = 0.5
    n_min: float = 5.0
    torque_max: float = 250.0
    rear_knee_max: float = math.radians(90.0)
    front_knee_min: float = math.radians(-100.0)
    joint_unit: float = math.radians(0.25)
    clearance_unit: float = 1e-3
    closure_unit: float = 1e-3
    curves: tuple = ()
    points: tuple = ()
    closure: str = "penalty"


@dataclass(frozen=True)
class ControlSet:
    """The control set of a piece (eqs 30-33) as the pointwise QP sees it: controls u =
    (tau, lambda), QP variables z = (u, s) with slacks s >= 0 on the elastic rows.

    Built by :func:`control_set` from a :class:`PieceSpec`; every array is read-only.

    Attributes
    ----------
    nh, nu : int
        Closure multipliers (0 in single support, 2 or 3) and controls (6 + nh).
    D : ndarray, shape (nu,)
        Control weights of L.
    box_lo, box_hi : ndarray, shape (nu,)
        The torque box (N m) and, with the penalty closure, the front normal force's bound.
    E, E_lo, E_hi : ndarray
        Rows E r within [E_lo, E_hi] on the rear (stance) reactions r (N): normal-force
        margins and friction; ``nE`` rows on ``nr`` reactions.
    exact_closure : bool
        A double support with the closure's acceleration rows d2C/dt2 = 0 (``nc`` of them).
    A_c, lo_c, hi_c : ndarray
        The front foot's rows on u (friction, normal forces).
    reaction_names, row_names, box_names : tuple of str
        Names of the reactions, of the QP's rows (reaction rows, closure rows, front rows)
        and of the box sides (torques, multipliers), for reports.
    n_rows, slack_rows, n_slack, slack_sign : the elastic rows' layout
        ``slack_rows`` index the rows that carry a slack, whose sign makes s >= 0 relax them.
    nz, Dz, z_lo, z_hi :
        The QP's variables, Hessian diagonal and box.
    """

    nh: int
    nu: int
    D: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    E: np.ndarray
    E_lo: np.ndarray
    E_hi: np.ndarray
    nE: int
    nr: int
    exact_closure: bool
    nc: int
    A_c: np.ndarray
    lo_c: np.ndarray
    hi_c: np.ndarray
    reaction_names: tuple
    row_names: tuple
    box_names: tuple
    n_rows: int
    slack_rows: np.ndarray
    n_slack: int
    slack_sign: np.ndarray
    nz: int
    Dz: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray


def control_set(spec: PieceSpec, ell: float) -> ControlSet:
    """The :class:`ControlSet` of a piece: its torque box, contact rows, friction and, in
    double support, the front foot's rows (eqs 30-33); ``ell`` the sole length (m)."""
    from .model import PAPER_TORQUE_NAMES

    if spec.kind == "ssp":
        if spec.nh:
            raise ArgumentError("single support has no closure")
    elif spec.nh not in (2, 3):
        raise ArgumentError(f"double-support closure size must be 2 or 3, got {spec.nh}")
    if spec.closure not in ("penalty", "exact"):
        raise ArgumentError(f"closure must be 'penalty' or 'exact', got {spec.closure!r}")
    nh = spec.nh
    nu = 6 + nh
    D = np.array([spec.D_tau] * 6 + [spec.D_lambda] * nh, dtype=float)
    f, nmin = spec.friction, spec.n_min
    box_lo = np.full(nu, -INF)
    box_hi = np.full(nu, INF)
    box_lo[:6], box_hi[:6] = -spec.torque_max, spec.torque_max
    if spec.kind == "ssp":  # r = (T_AB1, N_A1, N_B1)
        E = [[0, 1, 0], [0, 0, 1], [1, -f, -f], [-1, -f, -f]]
        E_lo, E_hi = [nmin, nmin, -INF, -INF], [INF, INF, 0.0, 0.0]
        reaction_names = ("T_AB1", "N_A1", "N_B1")
        row_names = ["N_A1 >= N_min (stance heel)", "N_B1 >= N_min (stance tip)",
                     "T_AB1 <= f N (stance friction)", "-T_AB1 <= f N (stance friction)"]
    else:  # r = (T_B1, N_B1)
        E = [[0, 1], [1, -f], [-1, -f]]
        E_lo, E_hi = [nmin, -INF, -INF], [INF, 0.0, 0.0]
        reaction_names = ("T_B1", "N_B1")
        row_names = ["N_B1 >= N_min (rear tip)", "T_B1 <= f N_B1 (rear friction)",
                     "-T_B1 <= f N_B1 (rear friction)"]
    E = np.array(E, dtype=float)
    E_lo, E_hi = np.array(E_lo), np.array(E_hi)
    nE = E.shape[0]
    exact_closure = spec.kind == "dsp" and spec.closure == "exact"
    nc = nh if exact_closure else 0  # acceleration-level closure rows
    A_c, lo_c, hi_c, front_names = [], [], [], []
    lam_names = ()
    if spec.kind == "dsp":  # front foot, eqs (32)-(33): u = (tau, lambda)
        e = np.eye(nu)
        A_c += [e[6] - f * e[7], -e[6] - f * e[7]]
        lo_c += [-INF, -INF]
        hi_c += [0.0, 0.0]
        front_names += ["T_AB6 <= f lambda_2 (front friction)", "-T_AB6 <= f lambda_2 (front friction)"]
        if nh == 3:
            A_c.append(e[7] - e[8] / ell)  # N_A6 = lambda_2 - lambda_3 / l
            lo_c.append(nmin)
            hi_c.append(INF)
            front_names.append("N_A6 >= N_min (front heel)")
        # the normal force at the point the foot rests on: N_A6 = lambda_2 (heel rocker)
        # or N_B6 = lambda_3 / l (flat); a box bound on lambda, or with the exact closure
        # (lambda then follows from the motion) an elastic row like the reactions
        j, bound = (7, nmin) if nh == 2 else (8, ell * nmin)
        name = "N_A6 >= N_min (front heel)" if nh == 2 else "N_B6 >= N_min (front tip)"
        if exact_closure:
            A_c.append(e[j])
            lo_c.append(bound)
            hi_c.append(INF)
            front_names.append(name)
            lam_names = ("lambda_1", "lambda_2", "lambda_3")[:nh]
        else:
            box_lo[j] = bound
            lam_names = ("lambda_1", name) if nh == 2 else ("lambda_1", "lambda_2", name)
    A_c = np.array(A_c, dtype=float).reshape(-1, nu)
    lo_c, hi_c = np.array(lo_c, dtype=float), np.array(hi_c, dtype=float)
    closure_names = [f"d2C{i + 1}/dt2 = 0 (closure)" for i in range(nc)]
    # QP variables z = (u, s): slacks s >= 0 on the elastic rows (the reaction rows, and
    # with the exact closure the front-foot rows too), cost contact_weight * s
    n_front = A_c.shape[0]
    n_elastic_front = n_front if exact_closure else 0
    slack_rows = np.r_[np.arange(nE), nE + nc + np.arange(n_elastic_front)].astype(int)
    n_slack = int(slack_rows.size)
    slack_lo = np.concatenate([E_lo, lo_c[:n_elastic_front]])
    out = ControlSet(
        nh=nh, nu=nu, D=D, box_lo=box_lo, box_hi=box_hi, E=E, E_lo=E_lo, E_hi=E_hi, nE=nE, nr=E.shape[1],
        exact_closure=exact_closure, nc=nc, A_c=A_c, lo_c=lo_c, hi_c=hi_c, reaction_names=reaction_names,
        row_names=tuple(row_names + closure_names + front_names),
        box_names=tuple(f"|{n}| <= torque_Nm" for n in PAPER_TORQUE_NAMES) + lam_names,
        n_rows=nE + nc + n_front, slack_rows=slack_rows, n_slack=n_slack,
        slack_sign=np.where(np.isfinite(slack_lo), 1.0, -1.0), nz=nu + n_slack,
        Dz=np.concatenate([D, np.full(n_slack, SLACK_QUADRATIC)]),
        z_lo=np.concatenate([box_lo, np.zeros(n_slack)]), z_hi=np.concatenate([box_hi, np.full(n_slack, INF)]))
    for value in vars(out).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return out


@dataclass(slots=True)
class NodeData:
    """The arrays of the node function at K nodes that do not depend on the control: the
    scratch data of :meth:`Piece.node_data` (and, its first part, :meth:`Piece.kinematics`),
    filled in order and read by the QP's assembly, the costate equations and the reactions.

    Shapes: K nodes, n free angles (phase coordinates), 7 paper angles, nh closure rows.

    Attributes
    ----------
    q, p : (K, n)
        Angles (rad) and momenta (kg m^2/s).
    c, s : (K, 7)
        cos and sin of the paper angles.
    M7, N7, Mo7 : (K, 7, 7)
        Mass matrix and its angle-derivative factors over the seven links.
    M, N, Mo : (K, n, n)
        The same in the phase's free angles.
    V_q, V_qq : (K, n)
        dV/dq and the diagonal of its Hessian; ``Vq7`` (K, 7) dV/dtheta.
    C, Phi, A6_second : closure (double support)
        C (K, nh), its Jacobian Phi (K, nh, n), the heel A6's second derivatives (K, 2, n).
    Minv, v, Nv, Kmat, v_q, T_q, T_qq :
        M^-1, the rates v = M^-1 p, N v, (dM/dq_j) v as columns, dv/dq, and the kinetic
        energy's q-derivatives at fixed p.
    pdot0, Bstar, cvel, a0, Au :
        dp/dt at u = 0, the control matrix B* = [B, Phi^T], Mdot v, and the accelerations
        qddot = a0 + Au u.
    Rc, JRc, m_row, n_row, dr_da, r0, R :
        The reactions r = r0 + R u and their parts (:meth:`Piece.reaction_terms`).
    Rd, JRd, dc_da, c0, Cu :
        The exact closure's acceleration rows d2C/dt2 = c0 + Cu u.
    """

    q: np.ndarray = None
    c: np.ndarray = None
    s: np.ndarray = None
    M7: np.ndarray = None
    N7: np.ndarray = None
    Mo7: np.ndarray = None
    M: np.ndarray = None
    N: np.ndarray = None
    Mo: np.ndarray = None
    V_q: np.ndarray = None
    V_qq: np.ndarray = None
    Vq7: np.ndarray = None
    C: np.ndarray = None
    Phi: np.ndarray = None
    A6_second: np.ndarray = None
    p: np.ndarray = None
    Minv: np.ndarray = None
    v: np.ndarray = None
    Nv: np.ndarray = None
    Kmat: np.ndarray = None
    v_q: np.ndarray = None
    T_q: np.ndarray = None
    T_qq: np.ndarray = None
    pdot0: np.ndarray = None
    Bstar: np.ndarray = None
    cvel: np.ndarray = None
    a0: np.ndarray = None
    Au: np.ndarray = None
    Rc: np.ndarray = None
    JRc: np.ndarray = None
    m_row: np.ndarray = None
    n_row: np.ndarray = None
    dr_da: np.ndarray = None
    r0: np.ndarray = None
    R: np.ndarray = None
    Rd: np.ndarray = None
    JRd: np.ndarray = None
    dc_da: np.ndarray = None
    c0: np.ndarray = None
    Cu: np.ndarray = None

    def set(self, **arrays) -> None:
        for name, value in arrays.items():
            setattr(self, name, value)


class QPWorkspace:
    """The ProxSuite solvers of a piece's pointwise QPs (:func:`bip_opt.control.solve_qp_batch`):
    a fast pass with moderate tolerances, then the strict defaults.  They warm-start from the
    previous node, which only changes which active set ProxSuite proposes first: the result
    is the exact KKT solution on an active set that is verified, so it does not depend on
    what the workspace solved before.  :class:`PhaseProblem` keeps one per piece; a call of
    :meth:`Piece.evaluate` without one uses a new one."""

    def __init__(self, control: ControlSet):
        # ProxSuite only has to find the active set that the exact KKT solve on it then
        # verifies, so moderate tolerances do
        self.solvers = (PointwiseQP(control.nz, control.n_rows, control.Dz, box_lower=control.z_lo,
                                    box_upper=control.z_hi, polish=False, eps_abs=1e-8, eps_rel=1e-10, max_iter=2000),
                        PointwiseQP(control.nz, control.n_rows, control.Dz, box_lower=control.z_lo,
                                    box_upper=control.z_hi, polish=False))


@dataclass
class NodeEval:
    """A batch of node evaluations.

    Attributes
    ----------
    ydot : ndarray, shape (K, ny)
        dy/dt (NaN rows where the pointwise QP could not be solved).
    jac : ndarray, shape (K, ny, ny) or None
        d ydot / dy (exact, for the active sets in ``act_row``/``act_box``).
    u : ndarray, shape (K, nu)
    slack : ndarray, shape (K, n_slack)
        Elastic slack of the elastic rows (N); 0 at a true solution.
    z_rows, z_box : ndarray
        QP multipliers (ProxSuite convention, control.py).
    reactions : ndarray, shape (K, nr)
        Rear/stance reactions r(x, u*) (N).
    penalty : ndarray, shape (K,)
        r_S psi_S + r_h psi_h.
    hamiltonian : ndarray, shape (K,)
    act_row, act_box : ndarray of int8
    failed : ndarray of bool, shape (K,)
    """

    ydot: np.ndarray
    jac: np.ndarray | None
    u: np.ndarray
    slack: np.ndarray
    z_rows: np.ndarray
    z_box: np.ndarray
    reactions: np.ndarray
    penalty: np.ndarray
    hamiltonian: np.ndarray
    act_row: np.ndarray
    act_box: np.ndarray
    failed: np.ndarray = field(default=None)
    qp_seconds: float = 0.0
    jac_seconds: float = 0.0


class Piece:
    """One smooth piece of a phase: its model, control set and penalties (immutable).

    Parameters
    ----------
    bip : BipModel
    chain : PlanarChain
    spec : PieceSpec
    """

    def __init__(self, bip, chain: PlanarChain, spec: PieceSpec):
        self.bip = bip
        self.chain = chain
        self.spec = spec
        self.kind = spec.kind
        ph = bip.phase(spec.kind)
        self.phase = ph
        self.idx = ph.paper_index.copy()  # free paper angles
        self.n = n = len(self.idx)
        self.nx = 2 * n
        self.ny = 4 * n
        self.control = control_set(spec, bip.foot.sole_length)  # checks the kind and closure first
        # its fields read as the piece's own (piece.E is piece.control.E): the node function
        # reads them at every evaluation
        self.__dict__.update(vars(self.control))
        self.theta_fixed = np.zeros(7)
        if spec.kind == "ssp":
            self.theta_fixed[0] = bip.theta1_flat
        self.B_act = np.array(ph.B)  # (n, 6), paper coordinates
        self.ell = bip.foot.sole_length
        self.theta6_flat = bip.theta6_flat
        # joint ranges (25): relative angle across joint j = row j + 1 of the DSP's S_inv
        S_inv = bip.dsp.S_inv
        rows = {1: (0.0, spec.rear_knee_max), 4: (spec.front_knee_min, 0.0), 5: (-bip.foot.gamma, 0.0)}
        self.J_joint = np.array([S_inv[j + 1] for j in sorted(rows)])[:, self.idx]
        self.J_joint_const = np.array([S_inv[j + 1] @ self.theta_fixed for j in sorted(rows)])
        self.joint_lo = np.array([rows[j][0] for j in sorted(rows)])
        self.joint_hi = np.array([rows[j][1] for j in sorted(rows)])
        self.curves = tuple(spec.curves)
        self.points = tuple(spec.points) if self.curves else ()
        #: (corner, unit) of the obstacles' top corners kept under the sole line (bip_opt.terrain)
        self.corners = tuple((c, zone.unit_or(spec.clearance_unit)) for zone in self.curves
                             for c in zone.corner_points())
        self.closure_scale = np.full(self.nh, spec.closure_unit)
        if self.nh == 3:
            self.closure_scale[2] = spec.closure_unit / self.ell
        for arr in (self.B_act, self.J_joint, self.joint_lo, self.joint_hi, self.theta_fixed, self.closure_scale):
            arr.setflags(write=False)

    def workspace(self) -> "QPWorkspace":
        """A new :class:`QPWorkspace` for this piece's pointwise QPs."""
        return QPWorkspace(self.control)

    # ------------------------------------------------------------------------------------
    def full_angles(self, q):
        """All seven paper angles (..., 7) from the piece's configuration (..., n)."""
        th = np.broadcast_to(self.theta_fixed, q.shape[:-1] + (7,)).astype(q.dtype)
        th[..., self.idx] = q
        return th

    def closure(self, q):
        """C (..., nh) (m, m[, rad]) and Phi (..., nh, n) of the front foot."""
        c, s = self.chain.trig(self.full_angles(q))
        P = self.chain.point("A6", c, s)
        JP = self.chain.point_jacobian("A6", c, s)[..., self.idx]
        C = [P[..., 0] - self.spec.heel_x, P[..., 1] - self.spec.heel_y]
        Phi = [JP[..., 0, :], JP[..., 1, :]]
        if self.nh == 3:
            C.append(q[..., 5] - self.theta6_flat)
            e5 = np.zeros(self.n)
            e5[5] = 1.0
            Phi.append(np.broadcast_to(e5, JP[..., 0, :].shape).astype(JP.dtype))
        return np.stack(C, axis=-1), np.stack(Phi, axis=-2)

    # --- the node function ---------------------------------------------------------------
    def kinematics(self, q) -> NodeData:
        """Configuration terms at K nodes (:class:`NodeData`, its first fields): trig, M7/N7/Mo7 (7 x 7), M/N/Mo (n x n),
        dV/dq and the diagonal of its Hessian (phase coordinates), dV/dtheta (all 7)."""
        ch, I = self.chain, self.idx
        c, s = ch.trig(self.full_angles(q))
        M7, N7, Mo7 = ch.mass_terms(c, s)
        ix = np.ix_(I, I)
        Vq7, Vqq7 = ch.potential_gradient(c, s)
        kin = NodeData(q=q, c=c, s=s, M7=M7, N7=N7, Mo7=Mo7, M=M7[:, ix[0], ix[1]], N=N7[:, ix[0], ix[1]],
                       Mo=Mo7[:, ix[0], ix[1]], V_q=Vq7[:, I], V_qq=Vqq7[:, I], Vq7=Vq7)
        if self.nh:
            C, Phi = self.closure(q)
            kin.C, kin.Phi = C, Phi
            kin.A6_second = ch.point_second("A6", c, s)[..., I]  # (K, 2, n)
        return kin

    def generalized_force(self, kin, v, a):
        """Q = M a - N (v o v) + dV/dq: the generalized force (N m) that produces the
        accelerations a at rates v (planar Lagrange equations in absolute angles)."""
        return (np.einsum("kij,kj->ki", kin.M, a) - np.einsum("kij,kj->ki", kin.N, v * v)
                + kin.V_q)

    def reaction_terms(self, kin, v):
        """Rear/stance reactions as r = r_const + dr_da a [- (lambda_1, lambda_2) in DSP].

        Momentum balance of the whole robot: the ground force is m (a_G - g); in single
        support the moment about B1 is d/dt(1^T M theta_dot) + 1^T dV/dtheta (the
        angular momentum about B1 is 1^T M theta_dot in absolute angles), shared by the
        sole ends, N_A1 = -Mz / l, N_B1 = F_y + Mz / l.

        Returns
        -------
        r_const : ndarray, shape (K, nr)
        dr_da : ndarray, shape (K, nr, n)
        extra : dict
            Rc, JRc (R_k com_k and z0 x R_k com_k, (K, 2, n)); m_row, n_row (SSP): more
            fields of the :class:`NodeData`.
        """
        ch, I = self.chain, self.idx
        Rc = _rotated(ch.com, kin.c, kin.s)[..., I]
        JRc = rot90_rows(Rc)
        m = ch.mass
        v2 = v * v
        F0 = -m * np.einsum("kij,kj->ki", Rc, v2) + ch.weight  # (0, m g) on level ground
        dF_da = m * JRc
        extra = dict(Rc=Rc, JRc=JRc)
        if self.kind == "dsp":
            return F0, dF_da, extra
        m_row = kin.M7.sum(axis=1)[:, I]
        n_row = kin.N7.sum(axis=1)[:, I]
        Mz0 = -np.einsum("ki,ki->k", n_row, v2) + kin.Vq7.sum(axis=1)
        extra.update(m_row=m_row, n_row=n_row)
        ell = self.ell
        r_const = np.stack([F0[:, 0], -Mz0 / ell, F0[:, 1] + Mz0 / ell], axis=1)
        dr_da = np.stack([dF_da[:, 0], -m_row / ell, dF_da[:, 1] + m_row / ell], axis=1)
        return r_const, dr_da, extra

    def node_data(self, Y) -> NodeData:
        """Everything at the K nodes ``Y`` (K, ny) that does not depend on u."""
        n = self.n
        q, p = Y[:, :n], Y[:, n:2 * n]
        st = self.kinematics(q)
        M, N, Mo = st.M, st.N, st.Mo
        Minv = np.linalg.inv(M)
        v = np.einsum("kij,kj->ki", Minv, p)
        Nv = np.einsum("kij,kj->ki", N, v)
        T_q = -v * Nv
        Kmat = _diag(Nv) - N * v[:, None, :]  # column j = (dM/dq_j) v
        v_q = -Minv @ Kmat
        Mov = np.einsum("kij,kj->ki", Mo, v)
        T_qq = -v[:, :, None] * v[:, None, :] * Mo + _diag(v * Mov) + np.swapaxes(Kmat, 1, 2) @ Minv @ Kmat
        st.set(p=p, Minv=Minv, v=v, Nv=Nv, Kmat=Kmat, v_q=v_q, T_q=T_q, T_qq=T_qq)
        st.pdot0 = -T_q - st.V_q
        Bstar = np.broadcast_to(self.B_act, (Y.shape[0], n, 6)).astype(M.dtype)
        if self.nh:
            Bstar = np.concatenate([Bstar, np.swapaxes(st.Phi, 1, 2)], axis=2)
        st.Bstar = Bstar
        # Mdot v, and the accelerations qddot = a0 + Au u
        st.cvel = v * Nv - np.einsum("kij,kj->ki", N, v * v)
        st.a0 = np.einsum("kij,kj->ki", Minv, st.pdot0 - st.cvel)
        st.Au = Minv @ Bstar
        r_const, dr_da, extra = self.reaction_terms(st, v)
        st.set(**extra)
        st.dr_da = dr_da
        st.r0 = r_const + np.einsum("kri,ki->kr", dr_da, st.a0)
        R = dr_da @ st.Au
        if self.kind == "dsp":
            R = R.copy()
            R[:, 0, 6] -= 1.0
            R[:, 1, 7] -= 1.0
        st.R = R
        if self.nc:
            c_const, dc_da, extra = self.closure_acceleration_terms(st, v)
            st.set(**extra)
            st.dc_da = dc_da
            st.c0 = c_const + np.einsum("kri,ki->kr", dc_da, st.a0)
            st.Cu = dc_da @ st.Au
        return st

    def closure_acceleration_terms(self, kin, v):
        """d2C/dt2 = c_const + dc_da a of the closure (m/s^2, m/s^2[, rad/s^2]): the heel
        A6's acceleration sum_k (z0 x R_k d_k a_k - R_k d_k v_k^2) (planar: no mixed
        second derivatives) and theta_6's; c_const (K, nc), dc_da (K, nc, n)."""
        I = self.idx
        _, D = self.chain.points["A6"]
        Rd = _rotated(D, kin.c, kin.s)[..., I]
        JRd = rot90_rows(Rd)
        K = v.shape[0]
        c_const = np.zeros((K, self.nc), dtype=np.result_type(Rd, v))
        c_const[:, :2] = -np.einsum("kij,kj->ki", Rd, v * v)
        dc_da = np.zeros((K, self.nc, self.n), dtype=c_const.dtype)
        dc_da[:, :2] = JRd
        if self.nc == 3:
            dc_da[:, 2, 5] = 1.0
        return c_const, dc_da, {"Rd": Rd, "JRd": JRd}

    def _qp_data(self, st, Y, params: StageParams):
        """g (K, nz), G (K, nr, nz), lower/upper (K, nr) of the pointwise QPs."""
        K = Y.shape[0]
        n, nu, nE = self.n, self.nu, self.nE
        w_p = Y[:, 3 * n:]
        g = np.concatenate([np.einsum("kiu,ki->ku", st.Bstar, w_p),
                            np.full((K, self.n_slack), -params.contact_weight, dtype=w_p.dtype)], axis=1)
        nc = self.nc
        G = np.zeros((K, self.n_rows, self.nz), dtype=st.R.dtype)
        G[:, :nE, :nu] = np.einsum("er,kru->keu", self.E, st.R)
        G[:, self.slack_rows, nu + np.arange(self.n_slack)] = self.slack_sign
        G[:, nE + nc:, :nu] = self.A_c
        shift = np.einsum("er,kr->ke", self.E, st.r0)
        if params.contact:
            lo_E, hi_E = self.E_lo - shift, self.E_hi - shift
        else:
            lo_E, hi_E = np.full((K, nE), -INF), np.full((K, nE), INF)
        lo_parts, hi_parts = [lo_E], [hi_E]
        if nc:  # d2C/dt2 = c0 + Cu u = 0, equality rows
            G[:, nE:nE + nc, :nu] = st.Cu
            lo_parts.append(-st.c0)
            hi_parts.append(-st.c0)
        lo_parts.append(np.broadcast_to(self.lo_c, (K, len(self.lo_c))))
        hi_parts.append(np.broadcast_to(self.hi_c, (K, len(self.hi_c))))
        return g, G, np.concatenate(lo_parts, axis=1), np.concatenate(hi_parts, axis=1)

    def penalty_terms(self, kin, r_S, r_h, t=None, nu: ClosureMultipliers | None = None):
        """The penalized violations at K nodes: list of (factor, v, dv/dq), v (K, j) in
        the penalty's units (0 where satisfied; branches on real parts, so complex-safe)
        and dv/dq (K, j, n); the penalty is 1/2 sum factor |v|^2 (eqs 36-39).  With
        closure multipliers ``nu`` (at times ``t``) the closure's v is c + nu / r_h:
        1/2 r_h |c + nu/r_h|^2 = nu^T c + 1/2 r_h |c|^2 + |nu|^2 / (2 r_h)."""
        q = kin.q
        sp = self.spec
        out = []
        if r_S > 0.0 and self.J_joint.size:
            phi = q @ self.J_joint.T + self.J_joint_const
            for viol, sgn in ((self.joint_lo - phi, -1.0), (phi - self.joint_hi, 1.0)):
                on = viol.real > 0
                v = np.where(on, viol, 0.0) / sp.joint_unit
                dv = np.where(on[..., None], sgn * self.J_joint / sp.joint_unit, 0.0)
                out.append((r_S, v, dv))
        if r_S > 0.0 and self.points:
            cols, dcols = [], []
            for name in self.points:
                P = self.chain.point(name, kin.c, kin.s)
                JP = self.chain.point_jacobian(name, kin.c, kin.s)[..., self.idx]
                X = P[:, 0]
                best = None
                for zone in self.curves:  # each violation in its zone's unit, the largest taken
                    f, df = zone.profile(X)
                    unit = zone.unit_or(sp.clearance_unit)
                    viol = (f - P[:, 1]) / unit
                    dviol = (df[:, None] * JP[:, 0] - JP[:, 1]) / unit
                    if best is None:
                        best = (viol, dviol)
                    else:
                        take = viol.real > best[0].real
                        best = (np.where(take, viol, best[0]), np.where(take[:, None], dviol, best[1]))
                on = best[0].real > 0
                cols.append(np.where(on, best[0], 0.0))
                dcols.append(np.where(on[:, None], best[1], 0.0))
            out.append((r_S, np.stack(cols, axis=1), np.stack(dcols, axis=1)))
        if r_S > 0.0 and self.corners:  # obstacles' top corners under the sole line (bip_opt.terrain)
            ends = [(self.chain.point(n, kin.c, kin.s), self.chain.point_jacobian(n, kin.c, kin.s)[..., self.idx])
                    for n in ("A6", "B6")]
            cols, dcols = [], []
            for corner, unit in self.corners:
                v, dv = sole_line_gap(corner, ends[0][0], ends[1][0], ends[0][1], ends[1][1])
                on = v.real > 0
                cols.append(np.where(on, v, 0.0) / unit)
                dcols.append(np.where(on[:, None], dv, 0.0) / unit)
            out.append((r_S, np.stack(cols, axis=1), np.stack(dcols, axis=1)))
        if self.nh and r_h > 0.0 and not self.exact_closure:
            c = kin.C / self.closure_scale
            if nu is not None:
                c = c + nu.at(t, self.nh) / r_h
            out.append((r_h, c, kin.Phi / self.closure_scale[:, None]))
        return out

    def _penalties(self, st, params: StageParams, t):
        """Value (K,) and q-gradient (K, n) of r_S psi_S + r_h psi_h (+ nu^T c)."""
        q = st.q
        val = np.zeros(q.shape[0], dtype=q.dtype)
        grad = np.zeros_like(q)
        nu = params.closure_multipliers if self.nh else None
        for factor, v, dv in self.penalty_terms(st, params.r_S, params.r_h, t, nu):
            val = val + 0.5 * factor * (v * v).sum(axis=1)
            grad = grad + factor * np.einsum("kj,kji->ki", v, dv)
        if nu is not None and params.r_h > 0.0:
            m = nu.at(t, self.nh)
            val = val - 0.5 * (m * m).sum(axis=1) / params.r_h
        return val, grad

    def _finish(self, st, Y, t, z, z_rows, params: StageParams):
        """ydot (K, ny) from the state, the QP solution z = (u, s) and its row multipliers."""
        n, nu, nE = self.n, self.nu, self.nE
        u = z[:, :nu]
        w_q, w_p = Y[:, 2 * n:3 * n], Y[:, 3 * n:]
        v, Minv, v_q = st.v, st.Minv, st.v_q
        pdot = st.pdot0 + np.einsum("kiu,ku->ki", st.Bstar, u)
        # dpdot/dq at fixed u (symmetric): -T_qq - V_qq + d(Phi^T lambda)/dq (diagonal)
        diag = -st.V_qq
        if self.nh:
            diag = diag + np.einsum("kji,kj->ki", st.A6_second, u[:, 6:8])
        pdot_q = -st.T_qq + _diag(diag)
        # -(dF/dx)^T w
        wdot_q = -(np.einsum("kji,kj->ki", v_q, w_q) + np.einsum("kij,kj->ki", pdot_q, w_p))
        wdot_p = -(np.einsum("kij,kj->ki", Minv, w_q) - np.einsum("kij,kj->ki", v_q, w_p))
        # dL/dx: penalties and tracking
        pen, pen_q = self._penalties(st, params, t)
        wdot_q = wdot_q + pen_q
        if params.kappa != 0.0 and params.tracking is not None:  # kappa < 0 only inside an arclength path
            tr = params.tracking
            dx = Y[:, :2 * n] - tr.x_ref(t)
            wdot_q = wdot_q + params.kappa * tr.W[:n] * dx[:, :n]
            wdot_p = wdot_p + params.kappa * tr.W[n:] * dx[:, n:]
        # mixed-constraint terms (dr/dx)^T rho, rho = E^T z_E, and (dc/dx)^T mu_c of the
        # exact closure rows
        rho = np.einsum("er,ke->kr", self.E, z_rows[:, :nE])
        mu_c = z_rows[:, nE:nE + self.nc] if self.nc else None
        if params.contact or np.any(rho != 0) or self.nc:
            rq, rp = self._reaction_vjp(st, u, pdot_q, rho, mu_c)
            wdot_q = wdot_q + rq
            wdot_p = wdot_p + rp
        ydot = np.concatenate([v, pdot, wdot_q, wdot_p], axis=1)
        reactions = st.r0 + np.einsum("kru,ku->kr", st.R, u)
        H = (np.einsum("ki,ki->k", w_q, v) + np.einsum("ki,ki->k", w_p, pdot)
             - 0.5 * np.einsum("ku,u,ku->k", u, self.D, u) - pen)
        return ydot, reactions, pen, H

    def _reaction_vjp(self, st, u, pdot_q, rho, mu_c=None):
        """(dr/dq)^T rho and (dr/dp)^T rho at fixed u (the chain rule through qddot), plus
        the same for the closure accelerations with mu_c when they are rows."""
        v, Minv, N, Mo, v_q = st.v, st.Minv, st.N, st.Mo, st.v_q
        a = st.a0 + np.einsum("kiu,ku->ki", st.Au, u)
        m = self.chain.mass
        v2 = v * v
        Rc, JRc = st.Rc, st.JRc
        # r = rho(q, v, a): partial derivatives, shape (K, nr, n)
        dF_dq = m * (-Rc * a[:, None, :] - JRc * v2[:, None, :])
        dF_dv = -2.0 * m * Rc * v[:, None, :]
        if self.kind == "ssp":
            a7 = self.full_rates(a)
            v27 = self.full_rates(v2)
            N7, Mo7 = st.N7, st.Mo7
            I = self.idx
            dMz_dq = (np.einsum("kij,kj->ki", N7, a7)[:, I] - st.n_row * a
                      + np.einsum("kij,kj->ki", Mo7, v27)[:, I] - Mo7.sum(axis=1)[:, I] * v2
                      + st.V_qq)
            dMz_dv = -2.0 * st.n_row * v
            ell = self.ell
            dr_dq = np.stack([dF_dq[:, 0], -dMz_dq / ell, dF_dq[:, 1] + dMz_dq / ell], axis=1)
            dr_dv = np.stack([dF_dv[:, 0], -dMz_dv / ell, dF_dv[:, 1] + dMz_dv / ell], axis=1)
        else:
            dr_dq, dr_dv = dF_dq, dF_dv
        # a = Minv (pdot - cvel(q, v)); da/dx = Minv [pdot_x - cvel_q E_q - cvel_v v_x - K_a E_q]
        Na = np.einsum("kij,kj->ki", N, a)
        K_a = _diag(Na) - N * a[:, None, :]
        Pv = _dN(Mo, v)
        Pv2 = _dN(Mo, v2)
        cvel_q = v[:, :, None] * Pv - Pv2
        cvel_v = _diag(st.Nv) + v[:, :, None] * N - 2.0 * N * v[:, None, :]
        # partial sums over the rows: (d/da, d/dv, d/dq at fixed v and a)^T of the weights
        ga = np.einsum("kri,kr->ki", st.dr_da, rho)
        gv0 = np.einsum("kri,kr->ki", dr_dv, rho)
        gq0 = np.einsum("kri,kr->ki", dr_dq, rho)
        if mu_c is not None:
            Rd, JRd = st.Rd, st.JRd
            ga = ga + np.einsum("kri,kr->ki", st.dc_da, mu_c)
            m2 = mu_c[:, :2]
            gq0 = gq0 + np.einsum("kri,kr->ki", -Rd * a[:, None, :] - JRd * v2[:, None, :], m2)
            gv0 = gv0 + np.einsum("kri,kr->ki", -2.0 * Rd * v[:, None, :], m2)
        # vector-Jacobian products with lam = Minv^T (d/da)^T
        lam = np.einsum("kji,kj->ki", Minv, ga)
        gv = gv0 - np.einsum("kji,kj->ki", cvel_v, lam)
        gq = (gq0 + np.einsum("kji,kj->ki", pdot_q, lam)
              - np.einsum("kji,kj->ki", cvel_q + K_a, lam) + np.einsum("kji,kj->ki", v_q, gv))
        gp = -np.einsum("kij,kj->ki", v_q, lam) + np.einsum("kji,kj->ki", Minv, gv)
        return gq, gp

    def full_rates(self, v):
        out = np.zeros(v.shape[:-1] + (7,), dtype=v.dtype)
        out[..., self.idx] = v
        return out

    # --- public ----------------------------------------------------------------------------
    def evaluate(self, t, Y, params: StageParams, act=None, jac: bool = False,
                 workspace: QPWorkspace | None = None) -> NodeEval:
        """Node function (and its Jacobian) at K nodes.

        Parameters
        ----------
        t : ndarray, shape (K,)
            Times (s, phase time; only the tracking term uses them).
        Y : ndarray, shape (K, ny)
            (q, p, w_q, w_p) per node.
        params : StageParams
        act : tuple of ndarray, optional
            Active sets (act_row (K, n_rows), act_box (K, nz)) to try first (a cache;
            the result is the verified QP optimum whatever is given).
        jac : bool
            Also the exact Jacobian d ydot / dy (complex step, active sets fixed).
        workspace : QPWorkspace, optional
            The pointwise QPs' solvers to use (a new one when absent).
        """
        Y = np.asarray(Y, dtype=float)
        t = np.asarray(t, dtype=float)
        st = self.node_data(Y)
        g, G, lo, hi = self._qp_data(st, Y, params)
        t0 = time.perf_counter()
        z, z_rows, z_box, act_row, act_box, failed = self.solve_qps(g, G, lo, hi, act, workspace)
        t_qp = time.perf_counter() - t0
        ydot, reactions, pen, H = self._finish(st, Y, t, z, z_rows, params)
        ydot[failed] = np.nan
        J = None
        t_jac = 0.0
        if jac:
            t0 = time.perf_counter()
            J = self.jacobian(t, Y, params, act_row, act_box)
            J[failed] = np.nan
            t_jac = time.perf_counter() - t0
        return NodeEval(ydot, J, z[:, :self.nu], z[:, self.nu:], z_rows, z_box, reactions, pen, H,
                        act_row, act_box, failed, t_qp, t_jac)

    def binding(self, t, Y, params: StageParams) -> dict:
        """Which constraints of the control set bind at K nodes (for failure messages).

        Returns
        -------
        dict
            name -> {"nodes": number of nodes where the side is active, "slack": the
            largest elastic slack a reaction row needed (N; > 0: the row cannot be met
            there), "t": the time of that slack or of the first active node}.
        """
        ev = self.evaluate(t, Y, params)
        out = {}
        ok = ~ev.failed
        for names, act in ((self.row_names, ev.act_row), (self.box_names, ev.act_box[:, : self.nu])):
            for i, name in enumerate(names):
                on = (act[:, i] != 0) & ok
                if on.any():
                    out[name] = {"nodes": int(on.sum()), "slack": 0.0, "t": float(t[np.argmax(on)])}
        for i, row in enumerate(self.slack_rows):
            s = np.where(ok, ev.slack[:, i], 0.0)
            if s.max() > 1e-6:
                j = int(np.argmax(s))
                entry = out.setdefault(self.row_names[row], {"nodes": 0, "slack": 0.0, "t": float(t[j])})
                entry["slack"], entry["t"] = float(s[j]), float(t[j])
        if ev.failed.any():
            out["pointwise QP unsolvable"] = {"nodes": int(ev.failed.sum()), "slack": 0.0,
                                              "t": float(t[np.argmax(ev.failed)])}
        return out

    def activity(self, t, Y, params: StageParams, act=None) -> np.ndarray:
        """Which sides of the control set and which penalties are active at K nodes:
        int8 (K, n_rows + nz + n_penalty_columns); the node function is smooth (C2)
        wherever this does not change.  ``act``: active sets to try first (a cache)."""
        Y = np.asarray(Y, dtype=float)
        ev = self.evaluate(t, Y, params, act=act)
        kin = self.kinematics(Y[:, : self.n])
        pen = [(v != 0).astype(np.int8) for _, v, _ in self.penalty_terms(kin, params.r_S, params.r_h, t,
                                                                         params.closure_multipliers)]
        return np.concatenate([ev.act_row, ev.act_box] + pen, axis=1)

    def qp_problem(self, Y, params: StageParams):
        """The pointwise QPs at K nodes (real): (g, G, lower, upper), box (z_lo, z_hi),
        Hessian Dz, in the form of :func:`bip_opt.control.kkt_residuals`."""
        Y = np.asarray(Y, dtype=float)
        g, G, lo, hi = self._qp_data(self.node_data(Y), Y, params)
        return g, G, lo, hi

    def jacobian(self, t, Y, params, act_row, act_box):
        """d ydot / dy (K, ny, ny) with the active sets held fixed.

        Complex step in the directions of x and w_p; the node function is linear in
        w_q, which enters only wdot = -(dF/dx)^T w, so those columns are written
        directly: d wdot_q / d w_q = -(dqdot/dq)^T, d wdot_p / d w_q = -M^-1.
        """
        K, ny = Y.shape
        n = self.n
        dirs = np.r_[0:2 * n, 3 * n:4 * n]  # x and w_p
        nd = dirs.size
        h = COMPLEX_STEP
        E = np.zeros((nd, ny))
        E[np.arange(nd), dirs] = 1.0
        Yc = (Y[:, None, :] + 1j * h * E[None]).reshape(K * nd, ny)
        tc = np.repeat(t, nd)
        rep = lambda a: np.repeat(a, nd, axis=0)  # noqa: E731
        st = self.node_data(Yc)
        g, G, lo, hi = self._qp_data(st, Yc, params)
        z, z_rows, _ = kkt_on_active_set(self.Dz, g, G, lo, hi, self.z_lo, self.z_hi,
                                         rep(act_row), rep(act_box))
        ydot, _, _, _ = self._finish(st, Yc, tc, z, z_rows, params)
        J = np.zeros((K, ny, ny))
        J[:, :, dirs] = np.swapaxes(ydot.imag.reshape(K, nd, ny) / h, 1, 2)
        # the w_q columns, from the real state (one node of each batch of directions)
        J[:, 2 * n:3 * n, 2 * n:3 * n] = -np.swapaxes(st.v_q[::nd].real, 1, 2)
        J[:, 3 * n:, 2 * n:3 * n] = -st.Minv[::nd].real
        return J

    def solve_qps(self, g, G, lo, hi, act=None, workspace: QPWorkspace | None = None):
        """Exact solutions of the K pointwise QPs (real data): :func:`bip_opt.control.solve_qp_batch`
        with the solvers of ``workspace`` (a new :class:`QPWorkspace` when absent).

        Returns
        -------
        z, z_rows, z_box, act_row, act_box, failed
        """
        workspace = workspace or self.workspace()
        return solve_qp_batch(workspace.solvers, self.Dz, g, G, lo, hi, self.z_lo, self.z_hi, act, PDAS_STEPS)


def _diag(v):
    """Batched diagonal matrices (..., n, n) from (..., n)."""
    n = v.shape[-1]
    out = np.zeros(v.shape + (n,), dtype=v.dtype)
    i = np.arange(n)
    out[..., i, i] = v
    return out


def _dN(Mo, z):
    """Matrix whose column j is (dN/dtheta_j) z: -diag(Mo z) + Mo diag(z) (planar)."""
    return -_diag(np.einsum("kij,kj->ki", Mo, z)) + Mo * z[:, None, :]


def _rotated(D, c, s):
    x = c * D[:, 0] - s * D[:, 1]
    y = s * D[:, 0] + c * D[:, 1]
    return np.stack([x, y], axis=-2)


def rot90_rows(R):
    """z0 x (.) applied to the 2-vectors stored along axis -2 (..., 2, n)."""
    return np.stack([-R[..., 1, :], R[..., 0, :]], axis=-2)


def closure_gradients(piece: Piece, x) -> np.ndarray:
    """d(C, dC/dt)/dx (2 nh, 2 n) of ``piece``'s closure at a state x = (q, p), by complex
    step (exact to round-off)."""
    n = piece.n

    def psi(xx):
        C, Phi = piece.closure(xx[:n][None])
        st = piece.node_data(np.concatenate([xx, np.zeros_like(xx)])[None])
        return np.concatenate([C[0], np.einsum("hi,i->h", Phi[0], st.v[0])])

    h = 1e-30
    return np.array([psi(x + 1j * h * np.eye(2 * n)[j]).imag / h for j in range(2 * n)]).T


class PhaseProblem:
    """The boundary value problem of a phase at one homotopy stage (problem protocol
    of :func:`bip_opt.bvp.solve_collocation`).

    The pieces follow one another in time: piece k covers [breaks[k], breaks[k+1]]
    (phase time, s, from 0), and a switch time is a mesh node at which the
    collocation scheme evaluates the left piece for the interval ending there and
    the right piece for the interval starting there.  y = (x, w), ny = 4 nq; x is
    fixed at both ends (49), w free.

    Parameters
    ----------
    pieces : list of Piece
    breaks : sequence of float, length len(pieces) + 1
    x0, x1 : ndarray, shape (2 nq,)
    params : StageParams
    cache : dict, optional
        Active sets of the last evaluation at each (piece, time); shared between the
        stages of a phase to save QP solves (it never changes a result).
    """

    def __init__(self, pieces, breaks, x0, x1, params: StageParams, cache=None, landing: bool = False):
        self.pieces = list(pieces)
        self.breaks = np.asarray(breaks, dtype=float)
        self.x0, self.x1 = np.asarray(x0, float), np.asarray(x1, float)
        self.params = params
        self.ny = self.pieces[0].ny
        self.nx = self.pieces[0].nx
        self.cache = {} if cache is None else cache
        #: the pointwise QPs' solvers, one QPWorkspace per piece (shared with with_params copies)
        self.workspaces = [p.workspace() for p in self.pieces]
        #: work counters of this problem: node evaluations (with and without the
        #: Jacobian), seconds in right-hand sides, in pointwise QPs and in Jacobians
        self.stats = dict(nodes=0, jacobian_nodes=0, rhs_seconds=0.0, qp_seconds=0.0, jacobian_seconds=0.0)
        self.landing = landing
        # the switches between pieces are junctions: x continuous; with ``landing`` the
        # front foot lands flat and at rest there (C3 = dC3/dt = 0, two multipliers pi
        # and a costate jump), otherwise w is continuous too
        self.junction_times = tuple(self.breaks[1:-1])
        self.junction_params = tuple(2 if landing else 0 for _ in self.junction_times)
        # exact closure: x(t1) = x1 is 2 nc conditions more than the motion can miss (it
        # stays on C = dC/dt = 0), and the costate is determined only up to the gradients
        # of those constraints; the terminal rows are the tangential part of x(t1) - x1
        # and, fixing that freedom, the constraint-gradient part of w(t1) set to zero
        self.terminal_gauge = None
        last = self.pieces[-1]
        if last.nc:
            G = self._constraint_gradients(self.x1)
            _, _, Vt = np.linalg.svd(G)
            self.terminal_gauge = (Vt[G.shape[0]:], G)

    def _constraint_gradients(self, x):
        """d(C, dC/dt)/dx (2 nc, nx) of the last piece's closure at a state x (complex step)."""
        return closure_gradients(self.pieces[-1], x)

    def with_breaks(self, breaks) -> "PhaseProblem":
        """The same problem with its pieces on other intervals ``breaks`` (the end
        states, parameters and landing unchanged): the mesh-time derivatives of
        :func:`bip_opt.gait.phase.end_state_hessian`."""
        out = PhaseProblem.__new__(PhaseProblem)
        out.__dict__.update(self.__dict__)
        out.breaks = np.asarray(breaks, dtype=float)
        out.junction_times = tuple(out.breaks[1:-1])
        out.stats = dict(nodes=0, jacobian_nodes=0, rhs_seconds=0.0, qp_seconds=0.0, jacobian_seconds=0.0)
        return out

    def with_params(self, params: StageParams) -> "PhaseProblem":
        out = PhaseProblem.__new__(PhaseProblem)
        out.__dict__.update(self.__dict__)
        out.params = params
        out.stats = dict(nodes=0, jacobian_nodes=0, rhs_seconds=0.0, qp_seconds=0.0, jacobian_seconds=0.0)
        return out

    def landing_conditions(self, x):
        """N(x) = (C3, dC3/dt) of the flat foot (rad, rad/s) and dN/dx (2, nx), at a switch
        state x (real or complex): theta_6 - theta_6_flat and the rate (M^-1 p)_6."""
        piece = self.pieces[-1]
        n = piece.n
        st = piece.node_data(np.concatenate([x, np.zeros_like(x)])[None])
        N = np.array([x[5] - piece.theta6_flat, st.v[0, 5]])
        dN = np.zeros((2, self.nx), dtype=st.v.dtype)
        dN[0, 5] = 1.0
        dN[1, :n] = st.v_q[0, 5]
        dN[1, n:] = st.Minv[0, 5]
        return N, dN

    def junction(self, i, yl, yr, p, jac=False):
        """Residuals at switch i (ny [+ 2]): x_R - x_L; w_R - w_L - (dN/dx)^T pi (landing)
        or w_R - w_L; N(x_L) (landing).  Interior-point conditions of Bryson and Ho:
        a condition on the state at an interior instant makes the costate jump along its
        gradient, by a free multiplier fixed by the condition."""
        nx, ny = self.nx, self.ny
        if not self.landing:
            res = yr - yl
            if not jac:
                return res
            return res, -np.eye(ny), np.eye(ny), np.zeros((ny, 0))
        xl = yl[:nx]
        N, dN = self.landing_conditions(xl)
        res = np.concatenate([yr - yl - np.concatenate([np.zeros(nx), dN.T @ p]), N])
        if not jac:
            return res
        d_yl = np.zeros((ny + 2, ny))
        d_yl[:ny] = -np.eye(ny)
        d_yl[ny:, :nx] = dN
        # d/dx of dN^T pi: only the rate row is nonlinear; its Hessian by complex step
        h = 1e-30
        for j in range(nx):
            e = np.zeros(nx, dtype=complex)
            e[j] = 1j * h
            _, dNc = self.landing_conditions(xl + e)
            d_yl[nx:ny, j] -= (dNc.T @ p).imag / h
        d_yr = np.vstack([np.eye(ny), np.zeros((2, ny))])
        d_p = np.zeros((ny + 2, 2))
        d_p[nx:ny] = -dN.T
        return res, d_yl, d_yr, d_p

    @property
    def defect_groups(self):
        """States and costates: the collocation defect is measured and reported for each."""
        return [np.arange(self.nx), np.arange(self.nx, self.ny)]

    def switch_times(self, t, y, pp, intervals, bisections: int = 30):
        """Where inside each interval the active set or a penalty first changes (NaN: none
        seen at its ends and midpoint), by bisection on the interpolant ``pp``.

        An interval is split there by the mesh refinement, so that the node function,
        which is only continuous where the activity changes, is smooth on each side.
        """
        intervals = np.asarray(intervals, dtype=int)
        out = np.full(intervals.size, np.nan)
        if intervals.size == 0:
            return out
        a, b = t[intervals], t[intervals + 1]
        h = b - a
        k_of = self.piece_of(a + 0.5 * h)
        for k, piece in enumerate(self.pieces):
            sel = np.flatnonzero(k_of == k)
            if sel.size == 0:
                continue

            def act(tau, k=k, piece=piece):
                return piece.activity(tau, pp(tau).T, self.params, act=self._cached_sets(k, tau))

            lo, hi = a[sel] + 1e-9 * h[sel], b[sel] - 1e-9 * h[sel]
            s_lo, s_hi, s_mid = act(lo), act(hi), act(0.5 * (lo + hi))
            end_differs = np.any(s_lo != s_hi, axis=1)
            mid_differs = np.any(s_mid != s_lo, axis=1)
            hi = np.where(~end_differs & mid_differs, 0.5 * (lo + hi), hi)
            cand = end_differs | mid_differs
            if not cand.any():
                continue
            lo, hi, s0 = lo[cand], hi[cand], s_lo[cand]
            for _ in range(bisections):  # to 2^-30 of the interval
                mid = 0.5 * (lo + hi)
                same = np.all(act(mid) == s0, axis=1)
                lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
            out[sel[cand]] = 0.5 * (lo + hi)
        return out

    def piece_of(self, t):
        """Piece index of each time (a switch time belongs to the piece it starts)."""
        return interval_index(self.breaks, t)

    def evaluate(self, t, y, jac=False):
        """NodeEval per piece and the piece of each node; y shape (ny, m)."""
        t = np.asarray(t, dtype=float)
        k_of = self.piece_of(t)
        out = []
        for k, piece in enumerate(self.pieces):
            sel = np.flatnonzero(k_of == k)
            if sel.size == 0:
                out.append((sel, None))
                continue
            act = self._cached_sets(k, t[sel])
            ev = piece.evaluate(t[sel], y[:, sel].T, self.params, act=act, jac=jac, workspace=self.workspaces[k])
            store = self.cache.setdefault(k, {})
            for j, tt in enumerate(t[sel]):
                store[float(tt)] = (ev.act_row[j], ev.act_box[j])
            self.cache.pop(("times", k), None)
            out.append((sel, ev))
        return out

    def evaluate_piece(self, k, t, Y):
        """NodeEval of piece k at times t (K,) and nodes Y (K, ny), with the cache."""
        return self.pieces[k].evaluate(t, Y, self.params, act=self._cached_sets(k, np.asarray(t, float)),
                                       workspace=self.workspaces[k])

    def _cached_sets(self, k, times):
        """Active sets to try first at ``times`` of piece k: those of the last evaluation at
        the same time, else at the nearest cached time (the sets change rarely along t)."""
        store = self.cache.get(k)
        if not store:
            return None
        key = ("times", k)
        if key not in self.cache:
            self.cache[key] = np.array(sorted(store))
        known = self.cache[key]
        j = np.clip(np.searchsorted(known, times), 1, known.size - 1) if known.size > 1 else np.zeros(times.size, int)
        if known.size > 1:
            j = np.where(np.abs(known[j - 1] - times) <= np.abs(known[j] - times), j - 1, j)
        sets = [store[float(known[i])] for i in j]
        return np.array([a for a, _ in sets]), np.array([b for _, b in sets])

    def rhs(self, t, y, jac=False):
        t0 = time.perf_counter()
        m = y.shape[1]
        F = np.empty((self.ny, m))
        J = np.empty((m, self.ny, self.ny)) if jac else None
        st = self.stats
        for sel, ev in self.evaluate(t, y, jac):
            if ev is None:
                continue
            F[:, sel] = ev.ydot.T
            st["qp_seconds"] += ev.qp_seconds
            st["jacobian_seconds"] += ev.jac_seconds
            if jac:
                J[sel] = ev.jac
        st["nodes"] += m
        st["jacobian_nodes"] += m if jac else 0
        st["rhs_seconds"] += time.perf_counter() - t0
        return F, (np.moveaxis(J, 0, 2) if jac else None)

    def bc(self, ya, yb):
        nx = self.nx
        if self.terminal_gauge is None:
            return np.concatenate([ya[:nx] - self.x0, yb[:nx] - self.x1])
        P, G = self.terminal_gauge
        return np.concatenate([ya[:nx] - self.x0, P @ (yb[:nx] - self.x1), G @ yb[nx:]])

    def bc_jac(self, ya, yb):
        nx, ny = self.nx, self.ny
        Ja = np.zeros((ny, ny))
        Jb = np.zeros((ny, ny))
        Ja[:nx, :nx] = np.eye(nx)
        if self.terminal_gauge is None:
            Jb[nx:, :nx] = np.eye(nx)
        else:
            P, G = self.terminal_gauge
            Jb[nx:nx + P.shape[0], :nx] = P
            Jb[nx + P.shape[0]:, nx:] = G
        return Ja, Jb


def phase_mesh(breaks, nodes_per_piece: int):
    """Mesh of a phase: ``nodes_per_piece`` uniform nodes on each piece, switches shared.

    Returns
    -------
    t : ndarray, shape (m,)
    switch_idx : ndarray of int
        Indices of the interior switch nodes.
    """
    parts, switch = [], []
    for k in range(len(breaks) - 1):
        tk = np.linspace(breaks[k], breaks[k + 1], nodes_per_piece)
        parts.append(tk if k == 0 else tk[1:])
        if k > 0:
            switch.append(sum(len(p) for p in parts[:-1]) - 1)
    return np.concatenate(parts), np.array(switch, dtype=int)
