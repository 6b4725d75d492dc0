"""Steps and sequences: build the phase specs from the configuration, solve them,
write ``DIR/<phase>.npz`` and ``DIR/summary.json``."""

from __future__ import annotations

import time
from pathlib import Path


from ..io import write_summary
from ..model import BipModel
from .phase import PhaseSpec, solve_phase
from .report import analyse, write_phase_file
from .transitions import heel_touch_state, standing_state, swap_legs, toe_off_state


def cyclic_step_specs(bip: BipModel, cfg: dict, t0: float = 0.0, origin_x: float = 0.0):
    """The cyclic step as [cyclic_dsp, cyclic_ssp] (heel-touch -> toe-off -> heel-touch).

    The double support runs in the frame of its rear foot; the single support that
    follows runs in the frame of the new stance foot, L further on.
    """
    g = cfg["gait"]
    L = g["step_length_m"]
    T = L / g["speed_m_s"]
    T_ds = g["dsp_fraction"] * T
    x_i = toe_off_state(bip, cfg)
    x_t = heel_touch_state(bip, cfg)
    x_f = swap_legs(bip, x_i)
    dsp = PhaseSpec("cyclic_dsp", "dsp", t0, T_ds, x_t, x_f, heel_x=L - bip.foot.sole_length,
                    heel_rocker=g["heel_rocker_s"], origin_x=origin_x)
    ssp = PhaseSpec("cyclic_ssp", "ssp", t0 + T_ds, T - T_ds, x_i, x_t, origin_x=origin_x + L)
    return [dsp, ssp]


def walk_specs(bip: BipModel, cfg: dict):
    """The walking sequence of Section 7: start_ssp, cyclic_dsp, cyclic_ssp, decel_dsp,
    stop_ssp.  Each phase is its own two-point problem; the end state of one is the
    start state of the next (the frames shift by L at each change of stance foot)."""
    g = cfg["gait"]
    L = g["step_length_m"]
    ell = bip.foot.sole_length
    T_ds = g["dsp_fraction"] * L / g["speed_m_s"]
    stand0 = standing_state(bip, cfg, "start")
    stand1 = standing_state(bip, cfg, "stop")
    x_t = heel_touch_state(bip, cfg)
    x_d = toe_off_state(bip, cfg, "decel_toe_off")
    t0 = 0.0
    start = PhaseSpec("start_ssp", "ssp", t0, cfg["start"]["duration_s"], stand0, x_t,
                      origin_x=0.0, curve=(0.0, L - ell))
    t0 += start.duration
    dsp, ssp = cyclic_step_specs(bip, cfg, t0=t0, origin_x=0.0)
    t0 = ssp.t0 + ssp.duration
    decel = PhaseSpec("decel_dsp", "dsp", t0, T_ds, x_t, swap_legs(bip, x_d, "decel_end"),
                      heel_x=L - ell, heel_rocker=g["heel_rocker_s"], origin_x=L)
    t0 += T_ds
    stop = PhaseSpec("stop_ssp", "ssp", t0, cfg["stop"]["duration_s"], x_d, stand1,
                     origin_x=2 * L, curve=(-L, -ell))
    return [start, dsp, ssp, decel, stop]


def _solve_one(bip, cfg, spec, out, say):
    res = solve_phase(bip, cfg, spec, progress=say)
    say(f"{spec.name}: analysing {res.t.size} nodes")
    entry, arrays = analyse(bip, cfg, res)
    write_phase_file(out / f"{spec.name}.npz", res, arrays)
    return entry


_WORKER = {}


def _worker_init(cfg, quiet):
    _WORKER["bip"] = BipModel()
    _WORKER["cfg"] = cfg
    _WORKER["quiet"] = quiet


def _worker_solve(spec, out):
    import sys

    t0 = time.perf_counter()

    def say(msg):
        if not _WORKER["quiet"]:
            print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    return _solve_one(_WORKER["bip"], _WORKER["cfg"], spec, Path(out), say)


def run(specs, bip: BipModel, cfg: dict, out_dir, progress=None, workers: int = 1) -> dict:
    """Solve the phases, write each phase file and the summary; return the summary.

    The phases are independent two-point problems (their end states are fixed by the
    transition states), so ``workers > 1`` solves them in that many processes; the
    results are the same as in sequence.
    """
    say = progress or (lambda m: None)
    out = Path(out_dir)
    t_start = time.perf_counter()
    if workers > 1 and len(specs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                                 initializer=_worker_init, initargs=(cfg, progress is None)) as pool:
            futures = [pool.submit(_worker_solve, spec, str(out)) for spec in specs]
            entries = [f.result() for f in futures]
    else:
        entries = [_solve_one(bip, cfg, spec, out, say) for spec in specs]
    energies = [e["energy_J"] for e in entries]
    duration = float(sum(s.duration for s in specs))
    by_name = {e["name"]: e for e in entries}
    cyclic = [by_name[n] for n in ("cyclic_dsp", "cyclic_ssp") if n in by_name]
    steady = None
    if len(cyclic) == 2:
        T = sum(e["t1"] - e["t0"] for e in cyclic)
        steady = sum(e["energy_J"] for e in cyclic) / T
    summary = {
        "paper": "Bessonnet, Chesse, Sardain, IJRR 23(10-11), 2004",
        "success": all(e["converged"] for e in entries),
        "sequence": [s.name for s in specs],
        "phases": entries,
        "total_energy_J": float(sum(energies)),
        "total_duration_s": duration,
        "mean_power_W": float(sum(energies) / duration),
        "steady_power_W": steady,
        "solve_seconds": time.perf_counter() - t_start,
        "workers": workers,
        "config": cfg,
    }
    write_summary(out / "summary.json", summary)
    return summary
