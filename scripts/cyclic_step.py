"""Generate the cyclic step of the paper with the Python API.

    python scripts/cyclic_step.py [--out results/cyclic]
"""

import argparse

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run
from bip_opt.model import BipModel

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/cyclic")
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config()
    summary = run(cyclic_step_specs(bip, cfg), bip, cfg, a.out, progress=print)
    raise SystemExit(0 if summary["success"] else 1)
