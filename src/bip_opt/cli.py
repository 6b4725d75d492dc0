"""The ``bip-opt`` command line.

Exit codes: 0 success, 1 a solver did not converge, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .errors import BipOptError

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT = 0, 1, 2


def model_summary(urdf=None) -> dict:
    """Dynamic summary of the robot: masses, foot triangle, M and G at standing."""
    from .dynamics import HamiltonianDynamics
    from .model import BipModel

    bip = BipModel(urdf)
    dyn = HamiltonianDynamics(bip, "ssp")
    d = dyn.create_data()
    half_pi = np.pi / 2
    th = np.array([half_pi, half_pi, -half_pi, -half_pi, bip.theta6_flat, half_pi])
    M = dyn.mass_matrix(d, th)
    G = dyn.gravity(d, th)
    com = bip.frame_positions(np.concatenate([[bip.theta1_flat], th]), ["hip"])["hip"]
    f = bip.foot
    return {
        "urdf": str(bip.urdf_path),
        "total_mass_kg": bip.total_mass,
        "gravity_m_s2": bip.gravity,
        "joints": list(bip.dsp.joint_names),
        "actuated_torques_paper_names": ["T21", "T32", "T73", "T74", "T45", "T56"],
        "foot": {
            "sole_length_m": f.sole_length,
            "tip_to_ankle_m": f.tip_to_ankle,
            "heel_to_ankle_m": f.heel_to_ankle,
            "ankle_height_m": f.ankle_height,
            "alpha_deg": float(np.degrees(f.alpha)),
            "beta_deg": float(np.degrees(f.beta)),
            "gamma_deg": float(np.degrees(f.gamma)),
        },
        "standing_single_support": {
            "theta_2_7_rad": th.tolist(),
            "hip_position_m": com.tolist(),
            "mass_matrix_diag_kg_m2": np.diag(M).tolist(),
            "mass_matrix_cond": float(np.linalg.cond(M)),
            "gravity_torque_Nm": G.tolist(),
        },
    }


def _cmd_model(args) -> int:
    summary = model_summary(args.urdf)
    if args.json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK
    f = summary["foot"]
    s = summary["standing_single_support"]
    print(f"BIP planar model from {summary['urdf']}")
    print(f"  total mass {summary['total_mass_kg']:.2f} kg, g = {summary['gravity_m_s2']} m/s^2")
    print(f"  joints (URDF chain order): {', '.join(summary['joints'])}")
    print(
        f"  foot: sole {f['sole_length_m']:.3f} m, tip-ankle {f['tip_to_ankle_m']:.3f} m, "
        f"ankle height {f['ankle_height_m']:.3f} m, alpha/beta/gamma = "
        f"{f['alpha_deg']:.2f}/{f['beta_deg']:.2f}/{f['gamma_deg']:.2f} deg"
    )
    print("  standing on the rear foot, legs straight, trunk upright:")
    print(f"    hip at X = {s['hip_position_m'][0]:.3f} m, Y = {s['hip_position_m'][1]:.3f} m")
    print("    diag M(q) [kg m^2]: " + " ".join(f"{v:.3f}" for v in s["mass_matrix_diag_kg_m2"]))
    print(f"    cond M(q): {s['mass_matrix_cond']:.1f}")
    print("    G(q) [N m]: " + " ".join(f"{v:.2f}" for v in s["gravity_torque_Nm"]))
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bip-opt",
        description="Optimal gait synthesis of the seven-link planar biped BIP "
        "(Bessonnet, Chesse, Sardain, IJRR 2004).",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("model", help="load the robot and print its dynamic summary")
    m.add_argument("--urdf", default=None, help="URDF file (default: the shipped robots/bip_planar.urdf)")
    m.add_argument("--json", action="store_true", help="print the summary as JSON")
    m.set_defaults(func=_cmd_model)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BipOptError as exc:
        if args.debug:
            raise
        print(f"bip-opt: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
