"""The commands' optimizations: the cyclic step (:func:`optimized_step`) and the walk
(:func:`optimized_walk`), with the optimized gait's TOML."""

from __future__ import annotations

import time

import numpy as np

from ...errors import BipOptError
from ..config import with_values as config_with_values
from ..report import PhaseOutcome
from .search import optimize_transitions
from .settings import FREE_KEYS


CYCLIC_SECTIONS = ("toe_off", "heel_touch", "gait")
END_SECTIONS = ("start", "decel_toe_off", "stop")
END_PHASES = ("start_ssp", "decel_dsp", "stop_ssp")


def end_specs(bip, cfg):
    from ..sequence import walk_specs

    return [s for s in walk_specs(bip, cfg) if s.name in END_PHASES]


def optimized_toml(cfg, what: str, results) -> str:
    from ..config import to_toml

    lines = [f"optimized gait of bip-opt {what} --optimize-transitions ({time.strftime('%Y-%m-%d %H:%M:%S')})"]
    for r in results:
        lines.append(f"{r.label}: {'converged' if r.success else 'NOT CONVERGED'} ({r.message}); "
                     f"J* {r.initial_cost:.3f} -> {r.cost:.3f}")
    lines.append("load it back with --config: the fixed-transition commands then solve the optimized gait")
    return to_toml(cfg, "\n".join(lines))


def optimized_step(bip, cfg, progress=None, workers: int = 1):
    """The cyclic step at its optimized transitions: (specs, cfg, results, extra) for
    :func:`bip_opt.gait.sequence.run` (``extra``: the summary block and the TOML)."""
    from ..sequence import cyclic_step_specs

    res = optimize_transitions(bip, cfg, CYCLIC_SECTIONS, cyclic_step_specs, progress, workers)
    res.label = "cyclic step"
    block = res.summary()
    return res.point.specs, res.cfg or cfg, res.point.results, {
        "summary": {"success": res.success, "transition_optimization": {"cyclic": block}},
        "files": {"optimized_gait.toml": optimized_toml(res.cfg or cfg, "step cyclic", [res])},
    }


def _cyclic_toe_off_start(cfg) -> dict:
    """{key: (the cyclic ``toe_off``'s value, that value clipped to ``decel_toe_off_bounds``)}
    of the decelerated toe-off values with a range (optimize.ends_start = "cyclic")."""
    bounds = cfg.table("decel_toe_off_bounds")
    out = {}
    for key in FREE_KEYS["toe_off"]:  # the decelerated toe-off's own duration is not a toe-off value
        lo, hi = getattr(bounds, key)
        if hi > lo:
            v = getattr(cfg.toe_off, key)
            out[key] = (v, float(np.clip(v, lo, hi)))
    return out


def decel_toe_off_from_cyclic(cfg):
    """The configuration with every value of ``decel_toe_off`` that has a range set to
    the cyclic ``toe_off``'s, clipped to its ``decel_toe_off_bounds`` (optimize.ends_start
    = "cyclic"): where none is clipped, the decelerating double support is then the
    cyclic one, whose solution exists at the cyclic optimum (docs/ocp.md)."""
    return config_with_values(cfg, {f"decel_toe_off.{key}": v for key, (_, v) in _cyclic_toe_off_start(cfg).items()})


def optimized_walk(bip, cfg, progress=None, workers: int = 1):
    """The walk at optimized transitions: the cyclic step's first (``toe_off``,
    ``heel_touch``), then, the cyclic transitions held there, the start, the
    decelerated toe-off and the stop together (the three phases that touch them)."""
    from ..sequence import cyclic_step_specs, walk_specs

    say = progress or (lambda m: None)
    cyc = optimize_transitions(bip, cfg, CYCLIC_SECTIONS, cyclic_step_specs, progress, workers)
    cyc.label = "cyclic step"
    runs = [cyc]
    if cyc.point.cfg is None or not cyc.point.success:
        raise BipOptError(f"the cyclic step could not be solved at its configured transitions: {cyc.message}")
    say("optimize: the start, the decelerated toe-off and the stop, at the optimized cyclic transitions")
    ends_cfg = cyc.cfg
    if cfg.optimize.ends_start == "cyclic":
        ends_cfg = decel_toe_off_from_cyclic(cyc.cfg)
        clipped = [f"{key} {v:.6g} -> {c:.6g}" for key, (v, c) in _cyclic_toe_off_start(cyc.cfg).items() if c != v]
        say("optimize: the decelerated toe-off starts at the optimized cyclic toe-off (optimize.ends_start)"
            + (f"; clipped to decel_toe_off_bounds: {', '.join(clipped)} (so the decelerating double support "
               "is not the cyclic one)" if clipped else ""))
    ends = optimize_transitions(bip, ends_cfg, END_SECTIONS, end_specs, progress, workers)
    ends.label = "start, deceleration and stop"
    runs.append(ends)
    if not ends.point.results:
        raise BipOptError(f"the start, deceleration and stop: {ends.message}")
    final = ends.cfg or cyc.cfg
    specs = walk_specs(bip, final)
    by_name = {}
    for run_ in runs:
        for spec, r in zip(run_.point.specs, run_.point.results):
            by_name[spec.name] = (spec, r)
    results = []
    for spec in specs:  # the cyclic phases were solved in the cyclic step's time frame
        old, r = by_name[spec.name]
        shift = spec.t0 - old.t0
        entry = dict(r.entry, t0=r.entry["t0"] + shift, t1=r.entry["t1"] + shift)
        results.append(PhaseOutcome(entry, dict(r.arrays, t=r.arrays["t"] + shift)))
    return specs, final, results, {
        "summary": {"success": all(r.success for r in runs),
                    "transition_optimization": {"cyclic": cyc.summary(), "ends": ends.summary()}},
        "files": {"optimized_gait.toml": optimized_toml(final, "walk", runs)},
    }
