"""The ``bip-opt`` command line.

Exit codes: 0 success, 1 a solver did not converge, 2 bad input (a bad value or path:
one line on stderr names it), 3 internal error (a bug: the traceback is printed), 130
interrupted (Ctrl-C or SIGTERM, for every command; workers stopped, the results
directory left as it was).  docs/runs.md describes what a run writes and when.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from .errors import BipOptError, ConfigError, ParameterError

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def model_summary(urdf=None) -> dict:
    """Dynamic summary of the robot: masses, foot triangle, M and G at standing."""
    from .dynamics import HamiltonianDynamics
    from .model import BipModel
    from .planar import PlanarChain
    from .urdf import robot_urdf_path

    bip = BipModel(None if urdf is None else robot_urdf_path(urdf))
    PlanarChain(bip)  # the closed forms against Pinocchio: a model that is not a planar biped is refused here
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
    _robot_override(args)  # a missing file named with its flag
    summary = model_summary(args.urdf)
    if args.json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK
    f = summary["foot"]
    s = summary["standing_single_support"]
    print(f"planar model from {summary['urdf']}")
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


def _progress(args):
    if args.quiet:
        return None
    t0 = time.perf_counter()
    return lambda msg: print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)


def _check_jobs(args):
    if args.jobs < 1:
        raise BipOptError(f"--jobs = {args.jobs}: must be >= 1")


def _check_machine(args, cfg) -> None:
    """The processes capped at what the machine holds, and the mesh limit checked against
    its memory (bip_opt.resources), before any solving."""
    args.jobs = _capped_processes(cfg, args.jobs, "--jobs")


def _capped_processes(cfg, requested: int, flag: str, default: bool = False) -> int:
    """The mesh limit checked against the memory, then ``requested`` processes capped at what
    the machine holds, with a warning naming ``flag`` (bip_opt.resources)."""
    from .io import warn
    from .resources import cap_processes, check_mesh_fits

    check_mesh_fits(cfg.solver.max_nodes, cfg.solver.nodes)  # one solve must fit; then as many as fit
    return cap_processes(requested, flag, cfg.solver.max_nodes, warn, default=default)


def _robot_override(args) -> dict | None:
    """``--urdf``: a shipped robot's name or an existing file (an error naming the flag), as
    the configuration's ``robot.urdf``; None without the flag."""
    from .urdf import SHIPPED_ROBOTS

    urdf = getattr(args, "urdf", None)
    if urdf is None:
        return None
    if urdf not in SHIPPED_ROBOTS and (Path(urdf).is_dir() or not Path(urdf).exists()):
        # (a file that is not a regular one is the loader's to refuse, with its own reason)
        raise ParameterError("urdf", urdf, f"a shipped robot ({', '.join(SHIPPED_ROBOTS)}) or a URDF file; "
                             f"{'it is a directory' if Path(urdf).is_dir() else 'no such file'}")
    return {"robot": {"urdf": urdf}}


def _load_config(args):
    """The configuration of ``--config``, its robot replaced by ``--urdf``'s."""
    from .gait.config import load_config

    return load_config(args.config, overrides=_robot_override(args))


def _print_config(args) -> int:
    """The shipped defaults with their comments, or the effective configuration of --config
    (and --urdf)."""
    from .gait.config import default_text, to_toml

    if args.config is None and args.urdf is None:
        print(default_text(), end="")
        return EXIT_OK
    cfg = _load_config(args)  # a bad path or value is an error here too
    given = " and ".join(f"{flag} {v}" for flag, v in (("--config", args.config), ("--urdf", args.urdf)) if v)
    print(to_toml(cfg, f"effective configuration: the defaults overridden by {given}"), end="")
    return EXIT_OK


def _solve(args, build_specs, optimized) -> int:
    """walk and step: configuration and feasibility checks, then the paths, then the solve.
    ``optimized``: the function of bip_opt.gait.optimize that solves this command with
    ``--optimize-transitions`` (``optimized_walk``, ``optimized_step``)."""
    _check_jobs(args)
    if args.print_config:
        return _print_config(args)
    cfg = _load_config(args)
    _check_machine(args, cfg)
    from .gait.sequence import run
    from .io import check_file_target
    from .model import BipModel

    bip = BipModel.for_config(cfg)
    specs = build_specs(bip, cfg)  # postures, balance, torques, reach: checked before any solving
    out = Path(os.path.realpath(args.out))
    html = Path(os.path.realpath(args.html)) if args.html else None
    if html is not None and not html.is_relative_to(out):
        check_file_target(html, "--html")  # one inside --out is written into its staging directory
    printed = []

    def before_commit(stage: Path, summary):
        # plots and a page inside --out belong to the all-or-nothing results directory
        if args.plot:
            from .viz import plot_results

            printed.extend(Path(args.out) / p.relative_to(stage) for p in plot_results(stage))
        if html is not None:
            from .viz import view_results

            inside = html.is_relative_to(out)
            view_results(stage, static_html=stage / html.relative_to(out) if inside else html)
            printed.append(args.html)

    progress = _progress(args)
    solve = None
    if args.optimize_transitions:
        from functools import partial

        solve = partial(optimized, bip, cfg, progress, workers=args.jobs)

    summary = run(specs, bip, cfg, args.out, progress=progress, workers=args.jobs,
                  before_commit=before_commit, solve=solve)
    for name, block in summary.get("transition_optimization", {}).items():
        print(optimization_line(name, block))
        held = [c["name"] for c in block.get("posture_conditions", []) if c["active"]]
        if held:
            print(f"  posture conditions held at the optimum: {', '.join(held)}")
    if summary.get("transition_optimization"):
        printed.append(str(Path(args.out) / "optimized_gait.toml"))
    if summary.get("steady_power_W") is not None:
        print(f"steady walking power {summary['steady_power_W']:.0f} W (cyclic step)")
    return _finish(args, summary, printed)


def optimization_line(name: str, block: dict) -> str:
    """The line that sums up a transition optimization's block of summary.json: what it did,
    the presolve's iterations on the fixed meshes counted beside the error-controlled ones
    (a presolve may do all the work, and the search none)."""
    state = "converged" if block["success"] else "NOT CONVERGED"
    pre = block.get("presolve") or {}
    steps = f"{block['iterations']} iterations"
    if pre.get("iterations") is not None:
        steps = f"{pre['iterations']} presolve iterations (fixed meshes) + {steps} with the error control"
    return (f"optimized transitions ({name}): {state}, J* {block['initial_total_cost']:.1f} -> "
            f"{block['total_cost']:.1f} in {steps}, {block['evaluations']} evaluations, "
            f"max |dJ*/dz| / J* = {block['max_scaled_projected_gradient']:.1e} (gtol {block['gtol']:g})")


#: the steps of ``bip-opt step``
STEPS = ("cyclic", "stair")


def _cmd_step(args) -> int:
    if args.which not in STEPS:
        raise BipOptError(f"unknown step {args.which!r}; available: {', '.join(STEPS)}")
    if args.out == "results/<which>":
        args.out = f"results/{args.which}"
    if args.which == "stair":
        if args.optimize_transitions:
            raise BipOptError("--optimize-transitions: not available for the stair step (only the cyclic step and the walk)")
        from .gait.sequence import stair_step_specs

        return _solve(args, stair_step_specs, None)
    from .gait.optimize import optimized_step
    from .gait.sequence import cyclic_step_specs

    return _solve(args, cyclic_step_specs, optimized_step)


def _cmd_walk(args) -> int:
    from .gait.optimize import optimized_walk
    from .gait.sequence import walk_specs

    def specs(bip, cfg):
        several = (args.steps or 1) > 1 or bool(cfg.steps) or any(o.step != "cyclic" for o in cfg.obstacles)
        if several and args.optimize_transitions:
            raise BipOptError("--optimize-transitions: optimizes the walk of one cyclic step only, not --steps "
                              "or [[step]] tables")
        try:
            return walk_specs(bip, cfg, steps=args.steps)
        except ParameterError as exc:
            if exc.param != "steps":
                raise
            raise BipOptError(exc.named({"steps": "--steps"})) from None

    return _solve(args, specs, optimized_walk)


def _finish(args, summary, printed) -> int:
    out = Path(args.out)
    for ph in summary["phases"]:
        status = "converged" if ph["converged"] else "NOT CONVERGED"
        close = ph["max_closure_residual_m"]
        extra = f", closure {1e3 * close:.2g} mm ({ph.get('closure_treatment')})" if close is not None else ""
        if ph.get("closure_fallback"):
            extra += " after the exact closure failed"
        print(f"{ph['name']}: {status}, J = {ph['cost']:.1f}, E = {ph['energy_J']:.1f} J{extra}")
    print(f"total energy {summary['total_energy_J']:.1f} J over {summary['total_duration_s']:.3f} s; "
          f"results in {out}/ (run {summary['run_id']})")
    for p in printed:
        print(p)
    if not summary["success"]:
        bad = [p for p in summary["phases"] if not p["converged"]]
        if bad:
            print(f"bip-opt: solver did not converge: {bad[0]['name']}: {bad[0]['message']}", file=sys.stderr)
        for name, block in summary.get("transition_optimization", {}).items():
            if not block["success"]:
                print(f"bip-opt: the transition optimization ({name}) did not converge: {block['message']}",
                      file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _cmd_sweep(args) -> int:
    """A gait map: the cyclic step over a grid of speed, step length (and k) on a Dask cluster."""
    from .gait.sweep import ProgressDisplay, SweepGrid, SweepInterrupted, load_sweep_file, parse_axis, run_sweep

    cfg = _load_config(args)
    if cfg.steps:
        raise ConfigError("step", f"{len(cfg.steps)} tables", "[[step]] tables give a walk's steps (bip-opt walk): a "
                          "sweep maps the cyclic step alone")
    axes = load_sweep_file(args.sweep) if args.sweep else {}
    if args.plot:  # the maps replace DIR/plots at the end: refuse now what could not be replaced then
        from .io import not_ours

        plots = Path(os.path.realpath(args.out)) / "plots"
        why = not_ours(plots, "plot directory") if plots.is_dir() and any(plots.iterdir()) else None
        if why:
            raise BipOptError(why)
    for opt, name in (("speed", "speed_m_s"), ("step_length", "step_length_m"), ("dsp_fraction", "dsp_fraction")):
        text = getattr(args, opt)
        if text is not None:
            axes[name] = parse_axis(text, name, "--" + opt.replace("_", "-"))
    grid = SweepGrid.make(cfg, **axes)
    if args.scheduler is None and (args.workers is None or args.workers >= 1):
        # the local cluster's workers, capped here so that the warning names the flag (run_sweep
        # refuses a bad number)
        from .resources import usable_cores

        args.workers = _capped_processes(cfg, args.workers or usable_cores(), "--workers",
                                         default=args.workers is None)
    display = ProgressDisplay(sys.stderr) if not args.quiet else None
    try:
        result = run_sweep(grid, cfg, args.out, workers=args.workers, scheduler=args.scheduler,
                           continuation=not args.no_continuation, retry=args.retry, progress=display,
                           connect_timeout_s=args.connect_timeout, optimize_transitions=args.optimize_transitions)
    except SweepInterrupted as exc:
        if display is not None:
            display.close()
        r = exc.result
        print(f"bip-opt: sweep interrupted: {r.solved} points solved in this run kept; {len(r.rows)} of "
              f"{grid.size} points in {Path(args.out) / 'sweep.csv'} (re-run the command to go on)", file=sys.stderr)
        raise
    finally:
        if display is not None:  # a bar left open on a terminal ends its line before any message
            display.close()
    counts = ", ".join(f"{result.count(s)} {s}" for s in ("converged", "not converged", "certified infeasible",
                                                         "infeasible", "error"))
    print(f"{grid.size} points: {counts}; {result.solved} solved in this run in {result.seconds:.1f} s, "
          f"{result.skipped} already done; {Path(args.out) / 'sweep.csv'}")
    ok = [r for r in result.rows if r["status"] == "converged"]
    if ok:
        best = min(ok, key=lambda r: r["cost_of_transport"])
        print(f"lowest cost of transport {best['cost_of_transport']:.3f} at V = {best['speed_m_s']:g} m/s, "
              f"L = {best['step_length_m']:g} m, k = {best['dsp_fraction']:g} ({best['step_energy_J']:.1f} J per step, "
              f"{best['steady_power_W']:.0f} W)")
    if args.optimize_transitions:
        counts = ", ".join(f"{sum(r.get('opt_status') == s for r in result.rows)} {s}"
                           for s in ("converged", "not converged", "no walkable start"))
        print(f"optimized transitions: {counts}")
        opt = [r for r in result.rows if r.get("opt_status") == "converged"]
        if opt:
            best = min(opt, key=lambda r: r["opt_cost_of_transport"])
            print(f"lowest cost of transport with optimized transitions {best['opt_cost_of_transport']:.3f} at "
                  f"V = {best['speed_m_s']:g} m/s, L = {best['step_length_m']:g} m, k = {best['dsp_fraction']:g} "
                  f"({best['opt_step_energy_J']:.1f} J per step, {best['opt_steady_power_W']:.0f} W)")
    if args.plot:
        from .viz import plot_results

        for path in plot_results(args.out):
            print(path)
    if not result.success:
        bad = [r for r in result.rows if r["status"] in ("not converged", "error") or r.get("opt_status") == "not converged"]
        first = bad[0]["message"] if bad[0]["status"] != "converged" else bad[0]["opt_message"]
        print(f"bip-opt: {len(bad)} points did not converge (first: {bad[0]['id']}: {first[:300]})", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _cmd_plot(args) -> int:
    from .viz import plot_results

    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    for p in plot_results(args.dir, out_dir=args.out, formats=formats, gif=not args.no_gif):
        print(p)
    return EXIT_OK


def _cmd_view(args) -> int:
    from .viz import view_results

    out = view_results(args.dir, static_html=args.static_html, open_browser=args.open, fps=args.fps)
    if args.static_html:
        print(out)
        return EXIT_OK
    return EXIT_INTERRUPTED  # the live viewer runs until Ctrl-C or SIGTERM


def _cmd_simulate(args) -> int:
    from .sim.report import simulate_directory

    result, out = simulate_directory(args.dir, args.out, config_path=args.config,
                                     feedforward_only=args.feedforward_only, video=not args.no_video,
                                     html=not args.no_html)
    print(out)
    print(f"bip-opt: {result.message}", file=sys.stderr)
    return EXIT_OK if result.success else EXIT_NOT_CONVERGED


def _cmd_export(args) -> int:
    from .gait.export import export_directory

    d = Path(args.dir)
    out = args.out if args.out is not None else d.parent / f"{d.name}-reference.{args.format}"
    print(export_directory(args.dir, out, rate=args.rate, fmt=args.format))
    return EXIT_OK


def _urdf_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--urdf", default=None, metavar="FILE",
                   help="the robot: a URDF file, or a shipped robot's name (bip_planar, human_planar); replaces the "
                   "configuration's robot.urdf (default: bip_planar; docs/model.md)")


def _solve_options(p: argparse.ArgumentParser, default_out: str) -> None:
    """Options shared by the solving commands (walk, step)."""
    p.add_argument("--config", default=None, help="gait configuration TOML (default: the shipped one)")
    _urdf_option(p)
    p.add_argument("--out", default=default_out, help=f"results directory (default: {default_out})")
    p.add_argument("--print-config", action="store_true", help="print the default configuration and exit")
    p.add_argument("--plot", action="store_true", help="write the plots into DIR/plots after solving")
    p.add_argument("--html", default=None, metavar="FILE", help="write a self-contained Meshcat HTML animation")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    from .resources import usable_cores

    p.add_argument("--jobs", type=int, default=min(2, usable_cores()),
                   help="phases solved in parallel processes (default: min(2, cores))")
    p.add_argument("--optimize-transitions", action="store_true",
                   help="make the transition states outputs: minimize the total criterion over the values with a "
                   "range in the <table>_bounds tables (docs/ocp.md); writes DIR/optimized_gait.toml")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bip-opt",
        description="Optimal gait synthesis of the seven-link planar biped BIP "
        "(Bessonnet, Chesse, Sardain, IJRR 2004).",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("model", help="load the robot and print its dynamic summary")
    _urdf_option(m)
    m.add_argument("--json", action="store_true", help="print the summary as JSON")
    m.set_defaults(func=_cmd_model)

    wk = sub.add_parser("walk", help="solve the walking sequence: start, cyclic step, deceleration, stop")
    _solve_options(wk, "results/walk")
    wk.add_argument("--steps", type=int, default=None, metavar="N",
                    help="cyclic steps between the start and the deceleration (default: the [[step]] tables', or 1); "
                         "each [[step]] gives the ground its single support lands on (docs/gait.md)")
    wk.set_defaults(func=_cmd_walk)

    st = sub.add_parser("step", help="solve a step (both phases) and write DIR/<phase>.npz, DIR/summary.json")
    st.add_argument("which", nargs="?", default="cyclic", choices=STEPS,
                    help="the step to solve: cyclic, or stair (onto the [stair] and up or down it, docs/gait.md)")
    _solve_options(st, "results/<which>")
    st.set_defaults(func=_cmd_step)

    sw = sub.add_parser("sweep", help="gait map: the cyclic step over a grid of speed and step length (Dask)",
                        description="Solve the cyclic step at every point of a grid of speed V, step length L and "
                        "optionally the double-support fraction k, on a local Dask cluster or an existing one; "
                        "one row per point in DIR/sweep.csv, written as points finish; re-running skips the points "
                        "done (docs/sweep.md). Axis values: START:STOP:COUNT (both ends included), a number, or "
                        "comma-separated numbers; an axis not given takes the configuration's value.")
    sw.add_argument("--config", default=None, help="gait configuration TOML (default: the shipped one)")
    _urdf_option(sw)
    sw.add_argument("--sweep", default=None, metavar="FILE",
                    help="TOML file with a [sweep] table (speed_m_s, step_length_m, dsp_fraction); options override it")
    sw.add_argument("--speed", default=None, metavar="SPEC", help="speeds V in m/s, e.g. 0.5:1.0:6")
    sw.add_argument("--step-length", default=None, metavar="SPEC", help="step lengths L in m, e.g. 0.4:0.6:5")
    sw.add_argument("--dsp-fraction", default=None, metavar="SPEC", help="double-support fractions k, e.g. 0.2,0.25")
    sw.add_argument("--out", default="results/sweep", help="sweep directory (default: results/sweep)")
    sw.add_argument("--workers", type=int, default=None,
                    help="worker processes of the local Dask cluster, one thread each (default: one per core)")
    sw.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="use the Dask scheduler at ADDRESS (tcp://host:port) instead of a local cluster")
    sw.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                    help="seconds to wait for --scheduler (default 10)")
    sw.add_argument("--optimize-transitions", action="store_true",
                    help="also optimize each point's transition states within the configuration's bounds "
                         "(opt_ columns, points/<id>/optimized/; docs/sweep.md)")
    sw.add_argument("--no-continuation", action="store_true",
                    help="solve every point from the direct stage instead of from a solved neighbour")
    sw.add_argument("--retry", action="store_true", help="solve again the points that did not converge")
    sw.add_argument("--plot", action="store_true", help="draw the maps into DIR/plots at the end")
    sw.add_argument("--quiet", action="store_true", help="no progress display")
    sw.set_defaults(func=_cmd_sweep)

    pl = sub.add_parser("plot", help="time charts, stick diagrams and a GIF of a results directory; "
                        "maps of a sweep directory")
    pl.add_argument("dir", help="results directory, or sweep directory (with sweep.csv)")
    pl.add_argument("--out", default=None, help="output folder (default: DIR/plots)")
    pl.add_argument("--formats", default="png,svg", help="comma-separated image formats (default: png,svg)")
    pl.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    pl.set_defaults(func=_cmd_plot)

    vw = sub.add_parser("view", help="play a results directory in Meshcat (Ctrl-C stops the server, exit 130)")
    vw.add_argument("dir", help="results directory")
    vw.add_argument("--static-html", default=None, metavar="FILE", help="write a self-contained HTML file instead")
    vw.add_argument("--open", action="store_true", help="open the browser")
    vw.add_argument("--fps", type=float, default=50.0, help="animation frame rate (default 50)")
    vw.set_defaults(func=_cmd_view)

    sm = sub.add_parser("simulate", help="play a walk or step directory in MuJoCo with PD tracking of the plan "
                        "(docs/simulation.md); exit 1 if the robot falls or a criterion is missed")
    sm.add_argument("dir", help="results directory of a converged walk or step")
    sm.add_argument("--out", default=None, help="output directory (default: DIR-sim beside DIR)")
    sm.add_argument("--config", default=None, metavar="FILE",
                    help="gait TOML whose [simulation] table replaces the run's (gains, step, contact)")
    sm.add_argument("--feedforward-only", action="store_true",
                    help="the planned torques alone, each phase from its planned start (reports the drift)")
    sm.add_argument("--no-video", action="store_true", help="skip simulation.mp4 and simulation.gif")
    sm.add_argument("--no-html", action="store_true", help="skip simulation.html (the Meshcat page)")
    sm.set_defaults(func=_cmd_simulate)

    ex = sub.add_parser("export", help="the planned sequence as one uniformly sampled time series (CSV or NPZ) "
                        "for a controller: joint angles, rates, accelerations, torques, contact forces")
    ex.add_argument("dir", help="results directory of a converged walk or step")
    ex.add_argument("--rate", type=float, default=1000.0, help="samples per second (default 1000)")
    ex.add_argument("--format", choices=("csv", "npz"), default="csv", help="file format (default csv)")
    ex.add_argument("--out", default=None, metavar="FILE", help="output file (default: DIR-reference.<format>)")
    ex.set_defaults(func=_cmd_export)
    return p


#: the flag of each library parameter whose value comes from the command line: a
#: ParameterError names the parameter, and the command line names its own flag instead
FLAGS = {"config": "--config", "sweep_file": "--sweep", "urdf": "--urdf", "workers": "--workers",
         "scheduler": "--scheduler", "connect_timeout_s": "--connect-timeout", "rate": "--rate", "fmt": "--format"}


def error_message(exc: BipOptError) -> str:
    """The one line printed for a user error: a parameter's error names its flag."""
    if isinstance(exc, ParameterError):
        return exc.named(FLAGS)
    return str(exc)


#: whether Ctrl-C or SIGTERM reached this run (:func:`main`)
_interrupted = False


def _on_stop(signum, frame):
    """SIGTERM, and Ctrl-C where it is not ignored: the same clean stop, remembered.  A C
    extension that the KeyboardInterrupt passes through may turn it into another exception
    (pybind11, in the middle of matplotlib's drawing, reports "incompatible function
    arguments"): the run still stops as interrupted, not as a bug."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def main(argv=None) -> int:
    global _interrupted
    parser = build_parser()
    args = parser.parse_args(argv)
    _interrupted = False
    previous = signal.signal(signal.SIGTERM, _on_stop)
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:  # not where Ctrl-C is ignored (a background job)
        signal.signal(signal.SIGINT, _on_stop)
    try:
        return args.func(args)
    except BipOptError as exc:
        if args.debug:
            raise
        print(f"bip-opt: error: {error_message(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("bip-opt: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as exc:
        if exc.filename is None or args.debug:  # not about a path: a bug
            return _internal_error()
        # a user path that cannot be read or written, met where no check named it
        print(f"bip-opt: error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception:  # a bug, not a user error: show it, but keep exit code 1 for "not converged"
        if _interrupted:  # a stop that an extension turned into another exception
            print("bip-opt: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        return _internal_error()
    finally:
        signal.signal(signal.SIGTERM, previous)
        if previous_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, previous_int)


def _internal_error() -> int:
    import traceback

    traceback.print_exc()
    return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
