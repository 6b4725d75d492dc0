"""Generate the whole walking sequence at a given speed and step length.

    python scripts/walk.py --speed 0.75 --step-length 0.5 [--urdf human_planar] [--out results/walk]

The hip speed at the heel-touch and toe-off transitions follows the walking speed;
every other gait parameter keeps its default (docs/gait.md).
"""

import argparse

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import run, walk_specs
from bip_opt.model import BipModel

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--speed", type=float, default=0.75, help="walking speed (m/s)")
    ap.add_argument("--step-length", type=float, default=0.5, help="step length (m)")
    ap.add_argument("--urdf", default="bip_planar", help="the robot: a shipped robot's name or a URDF file")
    ap.add_argument("--out", default="results/walk")
    a = ap.parse_args()
    over = {
        "gait": {"speed_m_s": a.speed, "step_length_m": a.step_length},
        "toe_off": {"hip_vx_m_s": a.speed},
        "heel_touch": {"hip_vx_m_s": a.speed},
        "robot": {"urdf": a.urdf},
    }
    cfg = load_config(overrides=over)
    bip = BipModel.for_config(cfg)
    summary = run(walk_specs(bip, cfg), bip, cfg, a.out, progress=print)
    print(f"total energy {summary['total_energy_J']:.1f} J")
    raise SystemExit(0 if summary["success"] else 1)
