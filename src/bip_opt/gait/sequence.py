"""Steps and sequences: build the phase specs from the configuration, solve them,
write ``DIR/<phase>.npz`` and ``DIR/summary.json``."""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from typing import TYPE_CHECKING

from ..errors import ConfigError, ParameterError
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
    L = cfg.gait.step_length_m
    _walk_obstacles_only(cfg)
    level = _gap_ends(bip, cfg, 0.0, None)
    dsp = _double_support(bip, cfg, "cyclic_dsp", t0, level, 0.0, origin_x, 0.0, "end_dsp")
    path = (-L, L - bip.foot.sole_length)
    ssp = dataclasses.replace(_single_support(bip, cfg, "cyclic_ssp", t0 + dsp.duration, level, level, origin_x + L, 0.0),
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
    that level steps go on before and after it (:func:`walk_specs` with a ``[[step]]``
    of that rise).
    """
    if cfg.obstacles:
        raise ConfigError("obstacle[0].x_m", list(cfg.obstacles[0].x_m), "the stair step has no obstacles: put them "
                          "in a walk's steps (bip-opt walk, [[obstacle]] step = i)")
    if cfg.steps:
        raise ConfigError("step", f"{len(cfg.steps)} tables", "[[step]] tables give a walk's steps (bip-opt walk): the "
                          "stair step is the [stair] table's")
    L, h = cfg.gait.step_length_m, cfg.stair.rise_m
    level, stair = _gap_ends(bip, cfg, 0.0, None), _gap_ends(bip, cfg, h, cfg)
    onto = _single_support(bip, cfg, "stair_onto_ssp", t0, level, stair, origin_x, 0.0)
    dsp = _double_support(bip, cfg, "stair_dsp", t0 + onto.duration, stair, h, origin_x, 0.0, "stair_dsp_end")
    after = _single_support(bip, cfg, "stair_after_ssp", t0 + L / cfg.gait.speed_m_s, stair, level, origin_x + L, h)
    check_contact_momentum(bip, cfg, [onto, dsp, after])
    return [onto, dsp, after]


def _gap_ends(bip, cfg, rise, gap_cfg) -> tuple:
    """(rise, heel-touch, toe-off, edge ahead, edge behind) of a gap between two footprints,
    the far one ``rise`` above the near one (m): the heel-touch that lands across it, the
    toe-off whose rear foot stands on its near side, and its edge (a ledge zone) in the
    frames of the single supports before and after it; the tables' states and no edge
    where it is level, else those of ``gap_cfg``'s ``[stair]``
    (:func:`~bip_opt.gait.transitions.stair_states`, computed once per gap)."""
    if rise == 0.0:
        return 0.0, heel_touch_state(bip, cfg), toe_off_state(bip, cfg), None, None
    return (rise, *stair_states(bip, gap_cfg), *stair_zones(bip, gap_cfg))


def _double_support(bip, cfg, name, t0, gap, rise, origin_x, origin_y, end_name):
    """The double support across ``gap`` (:func:`_gap_ends`): from its heel-touch to its
    toe-off with the legs exchanged, the front heel ``rise`` above the rear foot."""
    g = cfg.gait
    L = g.step_length_m
    return PhaseSpec(name, "dsp", t0, g.dsp_fraction * (L / g.speed_m_s), gap[1], swap_legs(bip, gap[2], end_name),
                     heel_x=L - bip.foot.sole_length, heel_y=rise, heel_rocker=g.heel_rocker_s, origin_x=origin_x,
                     origin_y=origin_y)


def _single_support(bip, cfg, name, t0, behind, ahead, origin_x, origin_y):
    """The single support between the gaps ``behind`` and ``ahead`` (:func:`_gap_ends`):
    from the toe-off on the near side of the one behind to the heel-touch across the one
    ahead; the clearance curve on the ramp between the two ground levels, the edge of each
    gap with a rise on its swing path."""
    g = cfg.gait
    L, ell = g.step_length_m, bip.foot.sole_length
    T = L / g.speed_m_s
    zones = tuple(z for z in (behind[4], ahead[3]) if z is not None)
    return PhaseSpec(name, "ssp", t0, T - g.dsp_fraction * T, behind[2], ahead[1], origin_x=origin_x, origin_y=origin_y,
                     curve=(-L, L - ell), levels=(-behind[0] if behind[0] else 0.0, ahead[0]), obstacles=zones)


def _walk_obstacles_only(cfg) -> None:
    """The cyclic step alone has no ``[[step]]``: ConfigError for an obstacle given a step's
    index, or for ``[[step]]`` tables (they are a walk's, not ignored)."""
    for i, o in enumerate(cfg.obstacles):
        if o.step != "cyclic":
            raise ConfigError(f"obstacle[{i}].step", o.step, 'belongs to a walk of several steps (bip-opt walk); '
                              'the cyclic step alone has the "cyclic" obstacles')
    if cfg.steps:
        raise ConfigError("step", f"{len(cfg.steps)} tables", "[[step]] tables give a walk's steps (bip-opt walk "
                          "--steps): the cyclic step alone (bip-opt step cyclic, bip-opt sweep) has none")


def walk_steps(cfg: GaitConfig, steps: int | None = None) -> tuple:
    """The cyclic steps of a walk: the ``[[step]]`` tables, then level steps up to ``steps``
    (:class:`~bip_opt.gait.config.WalkStep`); at least one.  ParameterError (``steps``) for
    fewer steps than tables."""
    from .config import WalkStep

    n = max(1, len(cfg.steps)) if steps is None else steps
    if n < 1:
        raise ParameterError("steps", steps, "must be at least 1")
    if n < len(cfg.steps):
        raise ParameterError("steps", steps, f"the configuration has {len(cfg.steps)} [[step]] tables: at least as many steps")
    return tuple(cfg.steps) + (WalkStep(),) * (n - len(cfg.steps))


def walk_specs(bip: BipModel, cfg: GaitConfig, steps: int | None = None):
    """The walking sequence of Section 7: start_ssp, the cyclic steps, decel_dsp, stop_ssp.
    Each phase is its own two-point problem; the end state of one is the start state of
    the next (the frames shift by L at each change of stance foot).

    One cyclic step (the default): cyclic_dsp, cyclic_ssp.  ``steps`` > 1, or ``[[step]]``
    tables (docs/gait.md, "Walks of several steps"): step1_dsp, step1_ssp, ..., each step's
    single support landing on the ground its table gives (a stair's rise, or level), each
    step's transitions its own (level ones are the tables', a stair's are
    :func:`~bip_opt.gait.transitions.stair_states`').  Refused before any solving
    (ConfigError naming ``step[i].rise_m``): a rise at the last step (the deceleration lands
    level), rises at two steps in a row (a single support would cross two edges),
    ``"cyclic"`` obstacles with rises (they lie between every two footprints, on level
    ground), an obstacle of a step that rises or of a step the walk does not have.  An
    obstacle of step i lies in the gap step i's single support lands across: that single
    support passes over it ahead, the next one behind."""
    g = cfg.gait
    L = g.step_length_m
    ell = bip.foot.sole_length
    tables = walk_steps(cfg, steps)
    rises = [0.0] + [s.rise_m for s in tables]  # r_k: F_{k+1} above F_k; F_0 and F_1 the start's
    _check_rises(cfg, rises)
    stand0 = standing_state(bip, cfg, "start")
    stand1 = standing_state(bip, cfg, "stop")
    level = _gap_ends(bip, cfg, 0.0, None)
    gaps = [level]  # gap k, between F_k and F_{k+1}
    for i, s in enumerate(tables):
        try:
            gaps.append(_gap_ends(bip, cfg, s.rise_m, dataclasses.replace(cfg, stair=s.stair(cfg.stair)))
                        if s.rise_m else level)
        except ConfigError as exc:
            raise _on_step(exc, s, i) from None
    named = [("cyclic_dsp", "cyclic_ssp")] if len(tables) == 1 else [(f"step{n}_dsp", f"step{n}_ssp")
                                                                      for n in range(1, len(tables) + 1)]
    x_d = toe_off_state(bip, cfg, "decel_toe_off")
    zones = obstacle_zones(bip, cfg)
    gap_zones = [zones] + [zones + obstacle_zones(bip, cfg, i) for i in range(len(tables))] + [zones]  # gap k
    start = PhaseSpec("start_ssp", "ssp", 0.0, cfg.start.duration_s, stand0, level[1],
                      origin_x=0.0, curve=(0.0, L - ell), obstacles=swing_obstacles(zones, L, (0.0, L - ell)))
    specs, t0, y = [start], start.duration, 0.0
    for n, (dsp_name, ssp_name) in enumerate(named, start=1):  # DSP_n: rear F_{n-1}; SSP_n: stance F_n
        dsp = _double_support(bip, cfg, dsp_name, t0, gaps[n - 1], rises[n - 1], (n - 1) * L, y,
                              f"{dsp_name}_end" if len(named) > 1 else "end_dsp")
        y += rises[n - 1]
        ssp = _single_support(bip, cfg, ssp_name, t0 + dsp.duration, gaps[n - 1], gaps[n], n * L, y)
        if gap_zones[n] or gap_zones[n - 1]:  # the obstacles on the swing path, ahead and behind
            ssp = dataclasses.replace(ssp, obstacles=ssp.obstacles + swing_obstacles(gap_zones[n], L, (-L, L - ell),
                                                                                     behind=gap_zones[n - 1]))
        specs += [dsp, ssp]
        t0 = ssp.t0 + ssp.duration
    N = len(named)
    decel = PhaseSpec("decel_dsp", "dsp", t0, cfg.decel_toe_off.dsp_duration_s, specs[-1].end,
                      swap_legs(bip, x_d, "decel_end"), heel_x=L - ell, heel_rocker=g.heel_rocker_s, origin_x=N * L,
                      origin_y=y)
    t0 += decel.duration
    stop = PhaseSpec("stop_ssp", "ssp", t0, cfg.stop.duration_s, x_d, stand1, origin_x=(N + 1) * L, origin_y=y,
                     curve=(-L, -ell), obstacles=swing_obstacles(zones, L, (-L, -ell), behind=gap_zones[N]))
    specs += [decel, stop]
    check_contact_momentum(bip, cfg, specs)
    return specs


def _check_rises(cfg, rises) -> None:
    """The walk's rises and its steps' obstacles (:func:`walk_specs`): ConfigError naming
    ``step[i].rise_m`` or ``obstacle[j].step``."""
    n_steps = len(rises) - 1
    for j, o in enumerate(cfg.obstacles):
        if o.step == "cyclic":
            continue
        if o.step >= n_steps:
            raise ConfigError(f"obstacle[{j}].step", o.step, f"the walk has {n_steps} steps (indices 0 to {n_steps - 1})")
        if rises[o.step + 1]:
            raise ConfigError(f"obstacle[{j}].step", o.step, f"step[{o.step}] rises by {rises[o.step + 1]:g} m: an "
                              "obstacle lies on level ground, in a gap without a stair")
    for i in range(n_steps):
        r = rises[i + 1]
        if not r:
            continue
        if i == n_steps - 1:
            raise ConfigError(f"step[{i}].rise_m", r, "must be 0 at the last step: the deceleration and the stop land on "
                              "level ground (add a level [[step]] after it, or --steps)")
        if i > 0 and rises[i]:
            raise ConfigError(f"step[{i}].rise_m", r, f"step[{i - 1}] rises too: a single support would cross two edges "
                              "(one level step between two rises)")
        if any(o.step == "cyclic" for o in cfg.obstacles):
            raise ConfigError(f"step[{i}].rise_m", r, '"cyclic" obstacles lie between every two footprints on level '
                              "ground: not with a stair in the walk (give each obstacle its step)")


def _on_step(exc: ConfigError, table, i: int) -> ConfigError:
    """A stair's refusal at the walk's ``[[step]]`` i reported against ``step[i].key`` where
    that table gave the value, else against the ``[stair]`` key it came from."""
    key = getattr(exc, "key", None)
    if not (isinstance(key, str) and key.startswith("stair.")):
        return exc
    name = key.split(".", 1)[1]
    return ConfigError(f"step[{i}].{name}", exc.value, exc.limit) if table.gave(name) else exc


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
