"""The independent feasibility check of a double support (tests/independent_dsp.py: Pinocchio
RNEA, trapezoid, SLSQP), on the default gait: it must find the feasible motion the NLP
finds there, or its "not feasible" at the certified points (benchmarks/bench_independent.py,
docs/results.md) would say nothing."""

from independent_dsp import DSPCheck, check

import numpy as np

from bip_opt.gait.config import load_config


def test_the_independent_check_solves_the_default_double_support(bip):
    out = check(bip, load_config(), maxiter=100)
    assert out["feasible"], out
    assert out["max_equality_violation"] < 1e-8 and out["max_inequality_violation_N"] < 1e-6
    assert out["max_abs_torque_Nm"] <= 250.0 + 1e-9
    assert out["max_heel_drift_m"] < 1e-3


def test_its_jacobians_are_its_residuals_derivatives(bip, rng):
    pr = DSPCheck(bip, load_config())
    z = pr.guess()
    d = rng.normal(size=z.size)
    for fun, jac in ((pr.eq, pr.eq_jac), (pr.ineq, pr.ineq_jac)):
        s = 1e-5
        fd = (fun(z + s * d) - fun(z - s * d)) / (2 * s)
        Jd = jac(z) @ d
        assert np.abs(fd - Jd).max() <= 1e-6 * max(1.0, np.abs(Jd).max())
