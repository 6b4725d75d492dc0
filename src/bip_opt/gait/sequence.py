"""Steps and sequences: build the phase specs from the configuration, solve them,
write ``DIR/<phase>.npz`` and ``DIR/summary.json``."""

from __future__ import annotations

import time
from functools import partial
from typing import TYPE_CHECKING

from ..io import StagedDirectory, write_summary
from ..jobs import SpareJobs, run_jobs
from ..model import BipModel
from .phase import PhaseSpec, solve_phase
from .report import analyse, write_phase_file
from .transitions import (check_contact_momentum, heel_touch_state, obstacle_zones, stair_states, stair_zones,
                          standing_state, swap_legs, swing_obstacles, toe_off_state)

if TYPE_CHECKING:  # annotations only: no import at run time
    from .config import GaitConfig


def cyclic_step_specs(bip: BipModel, cfg: GaitConfig, t0: float = 0.0, origin_x: float = 0.0):
    """The cyclic step as [cyclic_dsp, cyclic_ssp] (heel-touch -> toe-off -> heel-touch).

    The double support runs in the frame of its rear foot; the single support that
    follows runs in the frame of the new stance foot, L further on.
    """
    g = cfg.gait
    L = g.step_length_m
    T = L / g.speed_m_s
    T_ds = g.dsp_fraction * T
    x_i = toe_off_state(bip, cfg)
    x_t = heel_touch_state(bip, cfg)
    x_f = swap_legs(bip, x_i)
    dsp = PhaseSpec("cyclic_dsp", "dsp", t0, T_ds, x_t, x_f, heel_x=L - bip.foot.sole_length,
                    heel_rocker=g.heel_rocker_s, origin_x=origin_x)
    path = (-L, L - bip.foot.sole_length)
    ssp = PhaseSpec("cyclic_ssp", "ssp", t0 + T_ds, T - T_ds, x_i, x_t, origin_x=origin_x + L, curve=path,
                    obstacles=swing_obstacles(obstacle_zones(bip, cfg), L, path))
    check_contact_momentum(bip, cfg, [dsp, ssp])  # margins no motion between these ends can meet
    return [dsp, ssp]


def stair_step_specs(bip: BipModel, cfg: GaitConfig, t0: float = 0.0, origin_x: float = 0.0):
    """A stair (``[stair]``, docs/gait.md "Stairs") as [stair_onto_ssp, stair_dsp,
    stair_after_ssp]: from the cyclic toe-off on the ground, the swing foot lands on the
    stair ``rise_m`` higher (or lower); the double support with the front foot on it; the
    rear foot swings up (or down) onto it and lands at the cyclic heel-touch.  It takes the
    place of a single support, a double support and a single support of level walking
    (the cyclic step's durations), and starts and ends in the cyclic step's states, so
    that level steps go on before and after it.
    """
    g = cfg.gait
    L, ell, h = g.step_length_m, bip.foot.sole_length, cfg.stair.rise_m
    T = L / g.speed_m_s
    T_ds = g.dsp_fraction * T
    x_t_stair, x_i_stair = stair_states(bip, cfg)
    onto_edge, after_edge = stair_zones(bip, cfg)
    path = (-L, L - ell)
    onto = PhaseSpec("stair_onto_ssp", "ssp", t0, T - T_ds, toe_off_state(bip, cfg), x_t_stair, origin_x=origin_x,
                     curve=path, levels=(0.0, h), obstacles=(onto_edge,))
    dsp = PhaseSpec("stair_dsp", "dsp", t0 + T - T_ds, T_ds, x_t_stair, swap_legs(bip, x_i_stair, "stair_end_dsp"),
                    heel_x=L - ell, heel_y=h, heel_rocker=g.heel_rocker_s, origin_x=origin_x)
    after = PhaseSpec("stair_after_ssp", "ssp", t0 + T, T - T_ds, x_i_stair, heel_touch_state(bip, cfg),
                      origin_x=origin_x + L, origin_y=h, curve=path, levels=(-h, 0.0), obstacles=(after_edge,))
    check_contact_momentum(bip, cfg, [onto, dsp, after])
    return [onto, dsp, after]


def walk_specs(bip: BipModel, cfg: GaitConfig):
    """The walking sequence of Section 7: start_ssp, cyclic_dsp, cyclic_ssp, decel_dsp,
    stop_ssp.  Each phase is its own two-point problem; the end state of one is the
    start state of the next (the frames shift by L at each change of stance foot)."""
    g = cfg.gait
    L = g.step_length_m
    ell = bip.foot.sole_length
    stand0 = standing_state(bip, cfg, "start")
    stand1 = standing_state(bip, cfg, "stop")
    x_t = heel_touch_state(bip, cfg)
    x_d = toe_off_state(bip, cfg, "decel_toe_off")
    zones = obstacle_zones(bip, cfg)
    t0 = 0.0
    start = PhaseSpec("start_ssp", "ssp", t0, cfg.start.duration_s, stand0, x_t,
                      origin_x=0.0, curve=(0.0, L - ell), obstacles=swing_obstacles(zones, L, (0.0, L - ell)))
    t0 += start.duration
    dsp, ssp = cyclic_step_specs(bip, cfg, t0=t0, origin_x=0.0)
    t0 = ssp.t0 + ssp.duration
    decel = PhaseSpec("decel_dsp", "dsp", t0, cfg.decel_toe_off.dsp_duration_s, x_t, swap_legs(bip, x_d, "decel_end"),
                      heel_x=L - ell, heel_rocker=g.heel_rocker_s, origin_x=L)
    t0 += decel.duration
    stop = PhaseSpec("stop_ssp", "ssp", t0, cfg.stop.duration_s, x_d, stand1,
                     origin_x=2 * L, curve=(-L, -ell), obstacles=swing_obstacles(zones, L, (-L, -ell)))
    check_contact_momentum(bip, cfg, [start, decel, stop])  # the cyclic phases were checked above
    return [start, dsp, ssp, decel, stop]


def solve_one(bip: BipModel, job, say, blas_threads: int | None = 1):
    """The :class:`~bip_opt.gait.report.PhaseOutcome` of one job ``(cfg, spec, options)``
    (``options``: more keywords of :func:`~bip_opt.gait.phase.solve_phase`, or None)."""
    cfg, spec, options = job
    res = solve_phase(bip, cfg, spec, progress=say, blas_threads=blas_threads, **(options or {}))
    say(f"{spec.name}: analysing {res.t.size} nodes")
    return analyse(bip, cfg, res)


def expected_longest_first(job) -> tuple:
    """Sort key of a job ``(cfg, spec, options)``: double supports before single supports,
    error-controlled solves before fixed-mesh ones (on the cyclic step a double support
    takes 1.3-3 times its single support, and the error control adds 1-3 times the
    fixed-mesh solve's time), and a solve from scratch before one that goes on from a kept
    plan (``resume``, which skips the direct stage and the homotopy); a fixed-mesh solve
    from a kept plan, which then solves nothing, last."""
    _, spec, options = job
    options = options or {}
    fine, resumed = options.get("error_control", True), options.get("resume") is not None
    return resumed and not fine, spec.kind != "dsp", not fine, resumed


def solve_phases(bip: BipModel, cfg, specs, progress=None, workers: int = 1, blas_threads: int | None = 1,
                 options: dict | None = None) -> list:
    """The :class:`~bip_opt.gait.report.PhaseOutcome` of each phase, in ``workers`` processes
    if > 1 (the phases are independent two-point problems; same results either way).
    ``options``: more keywords of :func:`bip_opt.gait.phase.solve_phase`
    (``error_control``, ``fail_fast``)."""
    return solve_jobs(bip, [(cfg, spec, options) for spec in specs], progress, workers, blas_threads)


def solve_jobs(bip: BipModel, jobs, progress=None, workers: int = 1, blas_threads: int | None = 1,
               meanwhile=None, spare: SpareJobs | None = None) -> list:
    """The :class:`~bip_opt.gait.report.PhaseOutcome` of each job ``(cfg, spec, options)``:
    phases of possibly different configurations (several transition points at once,
    :meth:`bip_opt.gait.optimize.TransitionProblem.evaluate_many`), in ``workers``
    processes if > 1 (:func:`bip_opt.jobs.run_jobs`, the longest first); results in
    ``jobs`` order, the same either way.

    ``meanwhile``: a callable run once in this process, with the workers, when one of
    them is idle (the caller's own work that does not need the results: it then uses
    a core the last solves leave free); before the solves in one process.

    ``spare``: :class:`~bip_opt.jobs.SpareJobs` solved by the workers the batch leaves idle
    (none in one process: no worker is idle there)."""
    return run_jobs(partial(solve_one, bip, blas_threads=blas_threads), jobs, workers, progress=progress,
                    name=lambda job: f"phase {job[1].name}", order=expected_longest_first, meanwhile=meanwhile,
                    spare=spare)


def run(specs, bip: BipModel, cfg, out_dir, progress=None, workers: int = 1, before_commit=None,
        blas_threads: int | None = 1, solve=None) -> dict:
    """Solve the phases, write each phase file and the summary; return the summary.

    The phases are independent two-point problems (their end states are fixed by the
    transition states), so ``workers > 1`` solves them in that many processes; the
    results are the same as in sequence.

    ``out_dir`` is written all-or-nothing (:class:`bip_opt.io.StagedDirectory`): it is
    checked and locked before any solving, the files go to a staging directory beside
    it, and the previous results are replaced only once everything is written.  An
    exception, Ctrl-C or SIGTERM (workers included) leaves ``out_dir`` as it was.
    A phase that does not converge is written and reported like the others
    (``summary["success"]`` is False).

    Parameters
    ----------
    before_commit : callable(staging_dir, summary), optional
        Called after the result files are written into the staging directory and
        before it replaces ``out_dir``: whatever it writes there (plots) is part of
        the same all-or-nothing directory.
    blas_threads : int or None
        BLAS threads of each solving process (:func:`bip_opt.gait.phase.solve_phase`).
    solve : callable() -> (specs, cfg, results, extra), optional
        Replaces the solve of ``specs`` (``--optimize-transitions``): the phases it
        solved with their configuration, and ``extra``, a dict with ``summary`` (merged
        into summary.json) and ``files`` (name -> text, written beside it).
    """
    t_start = time.perf_counter()
    with StagedDirectory(out_dir) as stage:
        extra = {}
        if solve is None:
            results = solve_phases(bip, cfg, specs, progress, workers, blas_threads)
        else:
            specs, cfg, results, extra = solve()
        entries = [r.entry for r in results]
        for spec, r in zip(specs, results):
            write_phase_file(stage.path / f"{spec.name}.npz", spec, r.arrays, run_id=stage.run_id)
        summary = run_summary(specs, entries, time.perf_counter() - t_start, workers, cfg, stage.run_id)
        more = extra.get("summary", {})
        summary.update(more, success=bool(summary["success"] and more.get("success", True)))
        for name, text in extra.get("files", {}).items():
            (stage.path / name).write_text(text)
        write_summary(stage.path / "summary.json", summary)
        if before_commit is not None:
            before_commit(stage.path, summary)
        stage.commit()
    return summary


def run_summary(specs, entries, seconds, workers, cfg, run_id) -> dict:
    """summary.json of a run: its phases' entries (:func:`bip_opt.gait.report.analyse`), the
    total energy, duration and mean power, the steady power of a cyclic step, the seconds
    (wall) and workers, the configuration and the run id."""
    energies = [e["energy_J"] for e in entries]
    duration = float(sum(s.duration for s in specs))
    by_name = {e["name"]: e for e in entries}
    cyclic = [by_name[n] for n in ("cyclic_dsp", "cyclic_ssp") if n in by_name]
    steady = None
    if len(cyclic) == 2:
        T = sum(e["t1"] - e["t0"] for e in cyclic)
        steady = sum(e["energy_J"] for e in cyclic) / T
    return {
        "paper": "Bessonnet, Chesse, Sardain, IJRR 23(10-11), 2004",
        "run_id": run_id,
        "success": all(e["converged"] for e in entries),
        "sequence": [s.name for s in specs],
        "phases": entries,
        "total_energy_J": float(sum(energies)),
        "total_duration_s": duration,
        "mean_power_W": float(sum(energies) / duration),
        "steady_power_W": steady,
        "solve_seconds": seconds,
        "workers": workers,
        "config": cfg.to_dict(),
    }
