"""Result files: ``DIR/<phase>.npz`` per phase and ``DIR/summary.json``.

Writes are atomic (temporary file in the same folder, then ``os.replace``), so an
interrupted run never leaves a half-written file behind.

Phase file arrays (N time samples)
----------------------------------
=================  ===========  =====================================================
name               shape        meaning
=================  ===========  =====================================================
t                  (N,)         time (s), absolute within the sequence
theta              (N, 7)       paper angles theta_1..theta_7 (rad)
theta_dot          (N, 7)       their rates (rad/s)
q, qdot, p         (N, nq)      phase configuration, rates, momenta (nq = 6 or 7)
w                  (N, 2 nq)    costates (w_q, w_p)
tau                (N, 6)       URDF joint torques (N m), chain order j2 j3 j7 j4 j5 j6
tau_paper          (N, 6)       the paper's T21 T32 T73 T74 T45 T56 (N m)
joint_rates        (N, 6)       relative rates across the six actuated joints (rad/s)
lam                (N, 3)       front-foot multipliers (N, N, N m); zeros in SSP
contact_rear       (N, 3)       rear/stance foot (T, N_A, N_B) (N); N_A = 0 in DSP
contact_front      (N, 3)       front foot (T_AB6, N_A6, N_B6) (N); zeros in SSP
origin_x           ()           X of this phase's frame origin in the sequence (m)
kind               ()           "ssp" or "dsp"
name               ()           phase name
switch_time        ()           heel-rocker end t^t + eps (s); NaN in SSP
=================  ===========  =====================================================
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

PHASE_ARRAYS = (
    "t", "theta", "theta_dot", "q", "qdot", "p", "w", "tau", "tau_paper", "joint_rates",
    "lam", "contact_rear", "contact_front",
)  # fmt: skip


def _atomic_write(path: Path, write):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_phase(path, *, name: str, kind: str, origin_x: float = 0.0, switch_time: float = np.nan,
                **arrays) -> Path:
    """Write one phase file atomically; every array of :data:`PHASE_ARRAYS` is required."""
    missing = [k for k in PHASE_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"phase {name!r}: missing arrays {missing}")
    extra = sorted(set(arrays) - set(PHASE_ARRAYS))
    if extra:
        raise ValueError(f"phase {name!r}: unknown arrays {extra}")
    data = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
    N = data["t"].shape[0]
    for k, v in data.items():
        if v.shape[0] != N:
            raise ValueError(f"phase {name!r}: array {k!r} has {v.shape[0]} rows, t has {N}")
    data.update(name=np.array(name), kind=np.array(kind), origin_x=np.array(float(origin_x)),
                switch_time=np.array(float(switch_time)))
    _atomic_write(Path(path), lambda fh: np.savez(fh, **data))
    return Path(path)


def read_phase(path) -> dict:
    """A phase file as a dict of arrays (``name`` and ``kind`` as str, scalars as float)."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    for k in ("name", "kind"):
        out[k] = str(out[k])
    for k in ("origin_x", "switch_time"):
        out[k] = float(out[k])
    return out


def write_summary(path, summary: dict) -> Path:
    """summary.json, atomically, with NaN/inf written as null."""

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, (np.floating, float)):
            return float(v) if np.isfinite(v) else None
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        return v

    text = json.dumps(clean(summary), indent=2) + "\n"
    _atomic_write(Path(path), lambda fh: fh.write(text.encode()))
    return Path(path)


def read_results(directory) -> tuple[dict, list[dict]]:
    """(summary, phases in sequence order) of a results directory.

    Raises
    ------
    BipOptError
        Missing directory, summary.json or phase file.
    """
    from .errors import BipOptError

    d = Path(directory)
    if not d.is_dir():
        raise BipOptError(f"results directory not found: {d}")
    sp = d / "summary.json"
    if not sp.exists():
        raise BipOptError(f"not a results directory (no summary.json): {d}")
    summary = json.loads(sp.read_text())
    names = summary.get("sequence") or [p["name"] for p in summary.get("phases", [])]
    phases = []
    for n in names:
        f = d / f"{n}.npz"
        if not f.exists():
            raise BipOptError(f"phase file missing: {f}")
        phases.append(read_phase(f))
    return summary, phases
