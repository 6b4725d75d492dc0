"""Timing of solve_bvp_newton (trapezoid, fixed mesh) against solve_bvp_scipy.

Problems
--------
lq6    LQ two-point problem, random 3-state system (ny = 6), both state ends fixed.
lq24   The same with a random 12-state system and state weight r = 100 (ny = 24,
       stiff: Hamiltonian eigenvalues up to ~ +-20 over T = 2).
nl24   lq24 plus a nonlinearity eps * sin(y) in every row and a source term
       manufactured so that y*(t) = a sin(omega t + phi) is the exact solution.

Each solver starts from the same perturbed guess on a uniform mesh of N nodes
(N = 200, 400, 800); the own solver keeps the mesh, scipy (tol 1e-6) may refine it.
Median wall time over several runs; the max relative error against the reference
(multiple-shooting transition matrix for LQ, y* for nl24) is recorded too.

Run:  python benchmarks/bench_bvp.py   ->  benchmarks/results/bvp.json
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import scipy
from scipy.linalg import expm

from bip_opt.bvp import solve_bvp_newton, solve_bvp_scipy

T = 2.0
RUNS = 5
NODES = (200, 400, 800)


def lq_system(nx, r, seed):
    rng = np.random.default_rng(seed)
    nu = max(1, nx // 2)
    A = rng.normal(size=(nx, nx)) / np.sqrt(nx)
    B = rng.normal(size=(nx, nu))
    C = rng.normal(size=(nx, nx))
    Q = r * (C @ C.T / nx + 0.1 * np.eye(nx))
    R = np.eye(nu)
    M = np.block([[A, B @ np.linalg.solve(R, B.T)], [Q, -A.T]])
    return M, rng.normal(size=nx), rng.normal(size=nx)


def lq_reference(M, x0, xT, K=80):
    ny, n = M.shape[0], M.shape[0] // 2
    tau = np.linspace(0.0, T, K + 1)
    Phi = expm(M * (T / K))
    S = np.zeros((ny * (K + 1), ny * (K + 1)))
    rhs = np.zeros(ny * (K + 1))
    for k in range(K):
        S[k * ny:(k + 1) * ny, k * ny:(k + 1) * ny] = -Phi
        S[k * ny:(k + 1) * ny, (k + 1) * ny:(k + 2) * ny] = np.eye(ny)
    S[K * ny:K * ny + n, :n] = np.eye(n)
    S[K * ny + n:, K * ny:K * ny + n] = np.eye(n)
    rhs[K * ny:K * ny + n], rhs[K * ny + n:] = x0, xT
    z = np.linalg.solve(S, rhs).reshape(K + 1, ny)

    def y_ref(t):
        k = np.minimum(np.searchsorted(tau, t, side="right") - 1, K - 1)
        return np.stack([expm(M * (ti - tau[ki])) @ z[ki] for ti, ki in zip(t, k)], axis=1)

    return y_ref


def bc_fixed_state(n, x0, xT):
    ny = 2 * n
    Ba, Bb = np.zeros((ny, ny)), np.zeros((ny, ny))
    Ba[:n, :n] = np.eye(n)
    Bb[n:, :n] = np.eye(n)
    return (lambda ya, yb: np.concatenate([ya[:n] - x0, yb[:n] - xT]),
            lambda ya, yb: (Ba, Bb))


def make_lq(nx, r, seed):
    M, x0, xT = lq_system(nx, r, seed)
    fun = lambda t, y: M @ y  # noqa: E731
    jac = lambda t, y: np.repeat(M[:, :, None], np.size(t), axis=2)  # noqa: E731
    bc, bc_jac = bc_fixed_state(nx, x0, xT)
    return (fun, jac, bc, bc_jac), lq_reference(M, x0, xT)


def make_nl24(eps=0.5, seed=3):
    M, _, _ = lq_system(12, 100.0, seed)
    rng = np.random.default_rng(seed + 1)
    ny = 24
    a = rng.uniform(0.5, 1.5, ny)
    om = rng.uniform(0.5, 3.0, ny)
    ph = rng.uniform(0, 2 * np.pi, ny)
    ys = lambda t: a[:, None] * np.sin(om[:, None] * t + ph[:, None])  # noqa: E731
    dys = lambda t: (a * om)[:, None] * np.cos(om[:, None] * t + ph[:, None])  # noqa: E731

    def fun(t, y):
        # manufactured source: y* solves y' = M y + eps sin(y) + s(t) exactly
        s = dys(t) - M @ ys(t) - eps * np.sin(ys(t))
        return M @ y + eps * np.sin(y) + s

    def jac(t, y):
        J = np.repeat(M[:, :, None], np.size(t), axis=2)
        idx = np.arange(ny)
        J[idx, idx, :] += eps * np.cos(y)
        return J

    bc, bc_jac = bc_fixed_state(12, ys(np.array([0.0]))[:12, 0], ys(np.array([T]))[:12, 0])
    return (fun, jac, bc, bc_jac), ys


def timed(f, runs):
    times, res = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        res = f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), res


def main():
    rng = np.random.default_rng(0)
    problems = {
        "lq6": make_lq(3, 1.0, 20240611),
        "lq24": make_lq(12, 100.0, 5),
        "nl24": make_nl24(),
    }
    rows = []
    for name, (prob, yref) in problems.items():
        for N in NODES:
            t = np.linspace(0.0, T, N)
            yr = yref(t)
            y0 = yr + 0.3 * np.std(yr) * rng.normal(size=yr.shape) * np.sin(np.pi * t / T)
            for solver, call in (
                ("newton", lambda: solve_bvp_newton(*prob, t, y0, tol=1e-8)),
                ("scipy", lambda: solve_bvp_scipy(*prob, t, y0, tol=1e-6, max_nodes=20000)),
            ):
                med, best, res = timed(call, RUNS)
                ytr = yref(res.t)
                err = float(np.max(np.abs(res.y - ytr)) / np.max(np.abs(ytr)))
                row = dict(problem=name, ny=int(yr.shape[0]), N=N, solver=solver,
                           median_s=med, min_s=best, runs=RUNS, success=res.success,
                           status=res.status, n_nodes=res.n_nodes, niter=res.niter,
                           nfev=res.nfev, njev=res.njev, max_residual=res.max_residual,
                           max_rel_error=err)
                rows.append(row)
                print(f"{name:5s} N={N:4d} {solver:6s} {med*1e3:8.1f} ms  nodes {res.n_nodes:5d}"
                      f"  niter {res.niter:2d}  err {err:.1e}  ok {res.success}")
    out = dict(
        python=sys.version.split()[0], numpy=np.__version__, scipy=scipy.__version__,
        machine=platform.machine(), cpus=os.cpu_count(), rows=rows,
        notes="newton: trapezoid on the fixed uniform mesh, Newton tol 1e-8; scipy: "
              "Hermite-Simpson, tol 1e-6, may refine. max_rel_error at the final nodes.",
    )
    path = os.path.join(os.path.dirname(__file__), "results", "bvp.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
