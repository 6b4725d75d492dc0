"""Newton on a real phase: the cyclic single support of the shipped configuration
(about 3 s).  The exact node Jacobian at nodes of the solution against central
differences, and quadratic convergence seen in the residual history."""

import numpy as np
import pytest

from bip_opt.bvp import solve_collocation
from bip_opt.gait.config import load_config
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.pmp import PhaseProblem


@pytest.fixture(scope="module")
def solved(bip):
    cfg = load_config()
    spec = cyclic_step_specs(bip, cfg)[1]
    res = solve_phase(bip, cfg, spec)
    assert res.success, res.message
    return cfg, spec, res


def test_node_jacobian_at_the_solution(solved, rng):
    """At random nodes of the converged cyclic SSP where a central-difference step of
    every component leaves the QP's active set unchanged (away from its switches), the
    exact Jacobian agrees with the differences to 1e-6 relative (their own error is
    ~1e-9, test_pmp.py)."""
    _, spec, res = solved
    piece = res.pieces[0]
    t = res.t - spec.t0
    ev = piece.evaluate(t, res.y, res.params, jac=True)
    checked = 0
    for j in rng.permutation(t.size):
        y = res.y[j:j + 1]
        J_fd = np.zeros((piece.ny, piece.ny))
        smooth = True
        for k in range(piece.ny):
            h = 1e-6 * (1 + abs(y[0, k]))
            yp, ym = y.copy(), y.copy()
            yp[0, k] += h
            ym[0, k] -= h
            ep = piece.evaluate(t[j:j + 1], yp, res.params)
            em = piece.evaluate(t[j:j + 1], ym, res.params)
            if not (np.array_equal(ep.act_row, ev.act_row[j:j + 1]) and np.array_equal(em.act_row, ev.act_row[j:j + 1])
                    and np.array_equal(ep.act_box, ev.act_box[j:j + 1]) and np.array_equal(em.act_box, ev.act_box[j:j + 1])):
                smooth = False
                break
            J_fd[:, k] = (ep.ydot[0] - em.ydot[0]) / (2 * h)
        if not smooth:
            continue
        err = np.abs(J_fd - ev.jac[j]).max() / np.abs(ev.jac[j]).max()
        assert err < 1e-6, (j, err)
        checked += 1
        if checked == 8:
            break
    assert checked >= 5


def test_newton_converges_quadratically(solved, rng):
    """From the solution with its costates perturbed by 1 %, Newton's residuals obey
    |R_k+1| <= C |R_k|^2 with C = 1e-4 (measured 3e-7 to 3e-5) from |R| < 1e3 until
    round-off (|R| ~ 1e-8 of residual entries ~1e5).  A linearly converging iteration
    with rate 0.1 would have |R_k+1| / |R_k|^2 = 0.1 / |R_k|, 0.2 at |R_k| = 0.5."""
    _, spec, res = solved
    piece = res.pieces[0]
    t = res.t - spec.t0
    Y = res.y.T.copy()
    nx = piece.nx
    problem = PhaseProblem(res.pieces, res.breaks, Y[:nx, 0], Y[:nx, -1], res.params)
    Y[nx:] *= 1 + 1e-2 * rng.normal(size=Y[nx:].shape)
    out = solve_collocation(problem, t, Y, tol=1e-9, max_iter=10)
    assert out.success, out.message
    hist = out.residual_history
    assert hist[0] > 1e3
    steps = [(a, b) for a, b in zip(hist, hist[1:]) if a < 1e3 and b > 1e-7]
    assert len(steps) >= 2
    for a, b in steps:
        assert b <= 1e-4 * a * a, hist
    assert out.niter <= 6


def test_continuation_from_a_neighbouring_gait(solved, bip):
    """A phase of a nearby gait (0.8 m/s) started from the solution of the default one
    converges in one stage, to the solution the full plan finds from scratch."""
    _, _, res = solved
    cfg = load_config(overrides={"gait": {"speed_m_s": 0.8}})
    spec = cyclic_step_specs(bip, cfg)[1]
    near = solve_phase(bip, cfg, spec, initial=res)
    assert near.success and near.message.startswith("converged (from a neighbouring gait)")
    assert [s.label for s in near.stages] == ["neighbour"]
    scratch = solve_phase(bip, cfg, spec)
    assert scratch.success
    np.testing.assert_allclose(near.y, scratch.y, rtol=1e-6, atol=1e-6 * np.abs(scratch.y).max())
