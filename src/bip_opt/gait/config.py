"""Gait configuration: one TOML file, parsed once into frozen dataclasses before any solving.

The shipped ``bip_opt/data/default_gait.toml`` is both the defaults and the schema: a
user file overrides any subset of its keys; a key it does not have, or a value of
another type, is an error naming the key.  Ranges are checked here too; postures that
cannot be reached are checked where they are built (:mod:`bip_opt.gait.transitions`).

A transition value written ``"auto"`` follows the gait (docs/gait.md): the hip's speed
at toe-off and heel-touch is ``gait.speed_m_s``; its single-support travel
(1 - k) L is centred on ``gait.hip_travel_centre_m``; the decelerated toe-off hip lies
where the mean of the two speeds carries it over the double support.  They are
resolved here, so every consumer sees numbers.

:func:`load_config` returns a :class:`GaitConfig`: one frozen dataclass per table,
attribute access (``cfg.gait.speed_m_s``), ``cfg.to_dict()`` for JSON and
:func:`to_toml` for a file that loads back to the same configuration.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import tomllib
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from ..errors import ConfigError, ParameterError
from ..urdf import SHIPPED_ROBOTS, robot_urdf_path, shipped_urdf_path

DEFAULT_PATH = Path(str(files("bip_opt") / "data" / "default_gait.toml"))


def default_text() -> str:
    """The shipped default configuration (TOML text, with its comments)."""
    return DEFAULT_PATH.read_text()


def defaults() -> dict:
    return tomllib.loads(default_text())


def _merge(base: dict, over: dict, prefix: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, val in over.items():
        name = f"{prefix}{key}"
        if key not in base:
            known = sorted(base) + ([f"[[{OBSTACLE}]]", f"[[{STEP}]]"] if not prefix else [])
            raise ConfigError(name, val, f"unknown key; known keys here: {', '.join(known)}")
        ref = base[key]
        if ref == AUTO or name in AUTO_BY_CHOICE:
            if not (val == AUTO or (isinstance(val, (int, float)) and not isinstance(val, bool))):
                raise ConfigError(name, val, f'must be a number or "{AUTO}" (follow the gait)')
            out[key] = float(val) if val != AUTO else val
            continue
        if isinstance(ref, dict):
            if not isinstance(val, dict):
                raise ConfigError(name, val, "must be a table")
            out[key] = _merge(ref, val, name + ".")
            continue
        if isinstance(ref, bool):
            ok = isinstance(val, bool)
        elif isinstance(ref, int):
            ok = isinstance(val, int) and not isinstance(val, bool)
        elif isinstance(ref, float):
            ok = isinstance(val, (int, float)) and not isinstance(val, bool)
            val = float(val) if ok and isinstance(ref, float) else val
        elif isinstance(ref, list):
            ok = isinstance(val, list) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in val
            )
        else:
            ok = isinstance(val, type(ref))
        if not ok:
            raise ConfigError(name, val, f"must be of type {type(ref).__name__} like the default {ref!r}")
        out[key] = val
    return out


def given_keys(over: dict, base: dict, prefix: str = "") -> frozenset:
    """The "table.key" names of the values a user dict sets to something else than in
    ``base`` (the defaults; tables recursed into).  A file printed by ``--print-config``
    holds every key: only the values changed in it count as set."""
    out = set()
    for key, val in over.items():
        name = f"{prefix}{key}"
        ref = base.get(key) if isinstance(base, dict) else None
        if isinstance(val, dict):
            out |= given_keys(val, ref if isinstance(ref, dict) else {}, name + ".")
        elif val != ref:
            out.add(name)
    return frozenset(out)


#: what an "auto" value follows (module docstring), for messages that name it
AUTO_RULES = {
    "toe_off.hip_x_m": ("gait.hip_travel_centre_m - (1 - k) L / 2",
                        ("gait.hip_travel_centre_m", "gait.dsp_fraction", "gait.step_length_m")),
    "heel_touch.hip_x_m": ("gait.hip_travel_centre_m + (1 - k) L / 2",
                           ("gait.hip_travel_centre_m", "gait.dsp_fraction", "gait.step_length_m")),
    "toe_off.hip_vx_m_s": ("gait.speed_m_s", ("gait.speed_m_s",)),
    "heel_touch.hip_vx_m_s": ("gait.speed_m_s", ("gait.speed_m_s",)),
    "decel_toe_off.hip_x_m": ("heel_touch.hip_x_m + (V + decel_toe_off.hip_vx_m_s) T_DS' / 2 - L",
                              ("heel_touch.hip_x_m", "decel_toe_off.dsp_duration_s", "gait.step_length_m",
                               "decel_toe_off.hip_vx_m_s")),
    "decel_toe_off.dsp_duration_s": ("k L / V", ("gait.dsp_fraction", "gait.step_length_m", "gait.speed_m_s")),
}


def _value(cfg, name: str):
    table, key = name.split(".")
    d = cfg.table(table) if hasattr(cfg, "table") else cfg[table]
    return getattr(d, key) if hasattr(cfg, "table") else d[key]


def blame(cfg, keys, given=None, auto=None) -> tuple[str, object, str]:
    """Which key to name for a rule that the values of ``keys`` break together.

    The rule is reported against a key the user set (``given``: the configuration's
    :attr:`GaitConfig.given`), not one they left at its default: the first of ``keys``
    that was set, else the first.  A key whose value is "auto" stands for the keys it
    follows (:data:`AUTO_RULES`), which are then candidates too.

    Returns
    -------
    (key, value, note) : (str, object, str)
        ``note`` names the other keys set among ``keys`` with their values, and how an
        "auto" value among them was derived ("" if there is nothing to add).
    """
    given = cfg.given if given is None else given
    auto = cfg.auto if auto is None else auto
    order, notes = [], []
    for k in keys:
        if k in auto:
            formula, follows = AUTO_RULES[k]
            notes.append(f'{k} = "auto" = {formula} = {_value(cfg, k):.4g}')
            order += [f for f in follows if f not in order]
        elif k not in order:
            order.append(k)
    chosen = next((k for k in order if k in given), order[0])
    others = [f"{k} = {_value(cfg, k)!r}" for k in order if k in given and k != chosen]
    note = "; ".join(([f"with {', '.join(others)}"] if others else []) + notes)
    return chosen, _value(cfg, chosen), note


def _positive(cfg, section, key):
    v = cfg[section][key]
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"{section}.{key}", v, "must be > 0")


AUTO = "auto"
#: keys whose default is a number that also accept "auto" (docs/gait.md)
AUTO_BY_CHOICE = frozenset({"decel_toe_off.hip_x_m"})


def _resolve_auto(cfg: dict) -> dict:
    """Replace the ``"auto"`` transition values by the numbers they stand for (module docstring)."""
    g = cfg["gait"]
    V, L, k = g["speed_m_s"], g["step_length_m"], g["dsp_fraction"]
    half_travel = 0.5 * (1.0 - k) * L
    rule = {
        ("toe_off", "hip_x_m"): lambda: g["hip_travel_centre_m"] - half_travel,
        ("heel_touch", "hip_x_m"): lambda: g["hip_travel_centre_m"] + half_travel,
        ("toe_off", "hip_vx_m_s"): lambda: V,
        ("heel_touch", "hip_vx_m_s"): lambda: V,
    }
    out = copy.deepcopy(cfg)
    auto = set()
    for (section, key), f in rule.items():
        if out[section][key] == AUTO:
            out[section][key] = float(f())
            auto.add(f"{section}.{key}")
    d = out["decel_toe_off"]
    if d["dsp_duration_s"] == AUTO:
        d["dsp_duration_s"] = float(k * (L / V))  # as the cyclic T_DS = k T, to the bit
        auto.add("decel_toe_off.dsp_duration_s")
    if d["hip_x_m"] == AUTO:  # travel over the decelerating DSP at the mean speed, next stance frame
        T_ds = d["dsp_duration_s"]
        d["hip_x_m"] = float(out["heel_touch"]["hip_x_m"] + 0.5 * (V + d["hip_vx_m_s"]) * T_ds - L)
        auto.add("decel_toe_off.hip_x_m")
    for key in STAIR_AUTO:  # resolved with the robot (bip_opt.gait.transitions.stair_hip_shifts)
        if out["stair"][key] == AUTO:
            auto.add(f"stair.{key}")
    for section, table in out.items():
        for key, v in table.items():
            if v == AUTO and f"{section}.{key}" not in auto:
                raise ConfigError(f"{section}.{key}", v, '"auto" is not defined for this key')
    return out, frozenset(auto)


#: the stair's values that may be "auto": found with the robot's postures, not here
STAIR_AUTO = ("heel_touch_hip_dy_m", "toe_off_hip_dy_m")


def _check_finite(cfg: dict) -> None:
    """Every number of the configuration, list entries included, is finite (TOML has nan, inf)."""
    for section, table in cfg.items():
        for key, v in table.items():
            values = v if isinstance(v, list) else [v]
            for i, x in enumerate(values):
                if isinstance(x, float) and not math.isfinite(x):
                    where = f"entry {i} is {x}: " if isinstance(v, list) else ""
                    raise ConfigError(f"{section}.{key}", v, f"{where}must be finite")


#: the largest shift (m) of the hip's height at a stair's transitions (``stair.*_hip_dy_m``)
MAX_HIP_SHIFT_M = 0.25


def validate(cfg: dict, given=frozenset(), auto=frozenset()) -> dict:
    """Range checks; returns ``cfg``. Raises :class:`ConfigError`, naming the key the user
    set where a rule ties several (``given``, ``auto``: :func:`blame`)."""
    _check_finite(cfg)
    g = cfg["gait"]
    for key in ("speed_m_s", "step_length_m", "friction_coefficient"):
        _positive(cfg, "gait", key)
    if not g["min_normal_force_N"] >= 0.0:
        raise ConfigError("gait.min_normal_force_N", g["min_normal_force_N"], "must be >= 0")
    limit = math.degrees(math.atan(g["friction_coefficient"]))
    if not abs(g["slope_deg"]) < limit:
        raise ConfigError(
            "gait.slope_deg", g["slope_deg"],
            f"must lie in (-{limit:.2f}, {limit:.2f}) degrees: on a ground steeper than atan(gait.friction_coefficient) "
            f"= atan({g['friction_coefficient']:g}) no foot can stand still without sliding",
        )
    if not 0.0 < g["dsp_fraction"] < 1.0:
        raise ConfigError("gait.dsp_fraction", g["dsp_fraction"], "must lie in (0, 1)")
    T = g["step_length_m"] / g["speed_m_s"]
    T_ds = g["dsp_fraction"] * T
    if not g["heel_rocker_s"] > 0.0:
        raise ConfigError("gait.heel_rocker_s", g["heel_rocker_s"], "must be > 0")
    if not g["heel_rocker_s"] < T_ds:
        key, value, note = blame(cfg, ("gait.speed_m_s", "gait.step_length_m", "gait.dsp_fraction",
                                       "gait.heel_rocker_s"), given, auto)
        raise ConfigError(
            key, value,
            f"{note + ': ' if note else ''}the double support lasts T_DS = dsp_fraction * step_length_m / speed_m_s "
            f"= {g['dsp_fraction']:g} * {g['step_length_m']:g} / {g['speed_m_s']:g} = {T_ds:.4g} s, which must exceed "
            f"gait.heel_rocker_s = {g['heel_rocker_s']:g} s (the heel rocker lies inside the double support)",
        )
    _positive(cfg, "limits", "torque_Nm")
    lim = cfg["limits"]
    if not 0.0 < lim["rear_knee_max_deg"] <= 180.0:
        raise ConfigError("limits.rear_knee_max_deg", lim["rear_knee_max_deg"], "must lie in (0, 180]")
    if not -180.0 <= lim["front_knee_min_deg"] < 0.0:
        raise ConfigError("limits.front_knee_min_deg", lim["front_knee_min_deg"], "must lie in [-180, 0)")
    if cfg["clearance"]["height_m"] < 0.0:
        raise ConfigError("clearance.height_m", cfg["clearance"]["height_m"], "must be >= 0")
    st = cfg["stair"]
    if not 0.0 < st["edge_fraction"] < 1.0:
        raise ConfigError("stair.edge_fraction", st["edge_fraction"],
                          "must lie in (0, 1): the edge lies between the stance foot's tip and the landing heel")
    _positive(cfg, "stair", "margin_m")
    _positive(cfg, "stair", "penalty_unit_mm")
    for key in STAIR_AUTO:
        if st[key] != AUTO and not abs(st[key]) <= MAX_HIP_SHIFT_M:
            raise ConfigError(f"stair.{key}", st[key], f'must be "auto" or lie in [-{MAX_HIP_SHIFT_M}, {MAX_HIP_SHIFT_M}] (m)')
    for key in ("D_tau", "D_lambda", "joint_unit_deg", "clearance_unit_mm", "closure_unit_mm"):
        _positive(cfg, "weights", key)
    s = cfg["solver"]
    _positive(cfg, "solver", "paper_level")
    if s["closure"] not in ("exact", "penalty"):
        raise ConfigError("solver.closure", s["closure"], 'must be "exact" or "penalty"')
    if s["scheme"] not in ("hermite-simpson", "trapezoid"):
        raise ConfigError("solver.scheme", s["scheme"], 'must be "hermite-simpson" or "trapezoid"')
    if not 1e-8 <= s["tol"] <= 1e-1:
        raise ConfigError("solver.tol", s["tol"], "must lie in [1e-8, 0.1] (relative defect)")
    if not 1e-12 <= s["newton_tol"] <= 1e-3:
        raise ConfigError("solver.newton_tol", s["newton_tol"], "must lie in [1e-12, 1e-3]")
    _positive(cfg, "solver", "drift_tol_rad")
    cl = s["closure_levels"]
    if (any(not math.isfinite(v) for v in cl) or any(b <= a for a, b in zip(cl, cl[1:]))
            or any(v <= s["paper_level"] for v in cl)):
        raise ConfigError("solver.closure_levels", cl,
                          f"must be finite, increasing and above solver.paper_level = {s['paper_level']}")
    if not (isinstance(s["nodes"], int) and 5 <= s["nodes"] <= s["max_nodes"]):
        raise ConfigError("solver.nodes", s["nodes"], f"must be an integer in [5, max_nodes = {s['max_nodes']}]")
    _positive(cfg, "solver", "tol")
    if s["direct"] not in ("polynomial", "nlp"):
        raise ConfigError("solver.direct", s["direct"], 'must be "polynomial" or "nlp"')
    if not (isinstance(s["nlp_intervals"], int) and 2 <= s["nlp_intervals"] <= 2000):
        raise ConfigError("solver.nlp_intervals", s["nlp_intervals"], "must be an integer in [2, 2000]")
    if not (isinstance(s["nlp_max_intervals"], int) and s["nlp_intervals"] <= s["nlp_max_intervals"] <= 2000):
        raise ConfigError("solver.nlp_max_intervals", s["nlp_max_intervals"],
                          f"must be an integer in [solver.nlp_intervals = {s['nlp_intervals']}, 2000]")
    for section in ("start", "stop"):
        _positive(cfg, section, "duration_s")
    if not cfg["decel_toe_off"]["dsp_duration_s"] > g["heel_rocker_s"]:
        key, value, note = blame(cfg, ("decel_toe_off.dsp_duration_s", "gait.heel_rocker_s"), given, auto)
        raise ConfigError(key, value, f"{note + ': ' if note else ''}the decelerating double support lasts "
                          f"decel_toe_off.dsp_duration_s = {cfg['decel_toe_off']['dsp_duration_s']:.4g} s, which must "
                          f"exceed gait.heel_rocker_s = {g['heel_rocker_s']:g} s (the heel rocker lies inside it)")
    _validate_bounds(cfg)
    _validate_simulation(cfg)
    _validate_robot(cfg)
    return cfg


def _validate_simulation(cfg: dict) -> None:
    sim = cfg["simulation"]
    for key in ("timestep_s", "contact_timeconst_s", "contact_dampratio", "sphere_radius_m"):
        _positive(cfg, "simulation", key)
    for key in ("kp_Nm_rad", "kd_Nms_rad"):
        if not sim[key] >= 0.0:
            raise ConfigError(f"simulation.{key}", sim[key], "must be >= 0")
    if not sim["timestep_s"] <= 5e-3:
        raise ConfigError("simulation.timestep_s", sim["timestep_s"], "must be <= 5e-3 s")
    if not sim["contact_timeconst_s"] >= 2.0 * sim["timestep_s"]:
        raise ConfigError("simulation.contact_timeconst_s", sim["contact_timeconst_s"],
                          f"must be at least twice simulation.timestep_s = {sim['timestep_s']:g} s "
                          "(MuJoCo does not resolve a soft contact faster than two steps)")


#: the tables of bounds of --optimize-transitions and the transition each one bounds
BOUND_TABLES = {f"{name}_bounds": name for name in ("gait", "toe_off", "heel_touch", "start", "decel_toe_off", "stop")}
#: angles that must stay in [0, 90) degrees wherever they move (transitions._angle_param)
_ANGLE_KEYS = ("rear_heel_lift_deg", "front_toe_up_deg")


def _validate_bounds(cfg: dict) -> None:
    """[low, high] pairs, low <= high, the lift and toe-up angles within [0, 90); the
    [optimize] numbers in range."""
    for table in BOUND_TABLES:
        for key, v in cfg[table].items():
            name = f"{table}.{key}"
            if len(v) != 2:
                raise ConfigError(name, v, "must be [low, high], two numbers")
            lo, hi = float(v[0]), float(v[1])
            if lo > hi:
                raise ConfigError(name, v, f"low = {lo:g} must not exceed high = {hi:g}")
            if key in _ANGLE_KEYS and not (0.0 <= lo and hi < 90.0):
                raise ConfigError(name, v, "must lie in [0, 90) degrees")
    _validate_timing_bounds(cfg)
    o = cfg["optimize"]
    if o["closure"] not in ("exact", "penalty"):
        raise ConfigError("optimize.closure", o["closure"], 'must be "exact" or "penalty"')
    if o["ends_start"] not in ("cyclic", "configured"):
        raise ConfigError("optimize.ends_start", o["ends_start"], 'must be "cyclic" or "configured"')
    if o["presolve"] not in ("fixed_mesh", "none"):
        raise ConfigError("optimize.presolve", o["presolve"], 'must be "fixed_mesh" or "none"')
    for key in ("gtol", "max_step", "perturbation_size"):
        _positive(cfg, "optimize", key)
    if not o["max_step"] <= 1.0:
        raise ConfigError("optimize.max_step", o["max_step"], "must lie in (0, 1] (a fraction of each range)")
    if not o["perturbation_size"] <= 0.5:
        raise ConfigError("optimize.perturbation_size", o["perturbation_size"], "must lie in (0, 0.5]")
    for key, low in (("max_iterations", 1), ("central_differences", 0), ("perturbations", 0), ("seed", 0)):
        if o[key] < low:
            raise ConfigError(f"optimize.{key}", o[key], f"must be an integer >= {low}")


#: the values of --optimize-transitions that are durations (docs/ocp.md, "Free timing"):
#: they move the phases' pieces' end times, whose gradient is the Hamiltonian's
TIMING_KEYS = frozenset({"gait.dsp_fraction", "gait.heel_rocker_s", "start.duration_s", "stop.duration_s",
                         "decel_toe_off.dsp_duration_s"})


def _validate_timing_bounds(cfg: dict) -> None:
    """The ranges of the free durations: k within (0, 1), durations > 0 (the heel rocker
    within each double support is a condition of the search, docs/ocp.md, "Free timing")."""
    for value in sorted(TIMING_KEYS):
        table, key = value.split(".")
        name = f"{table}_bounds.{key}"
        low, high = 0.0, (1.0 if value == "gait.dsp_fraction" else None)
        lo, hi = cfg[f"{table}_bounds"][key]
        if lo < hi and not (lo > low and (high is None or hi < high)):
            raise ConfigError(name, cfg[f"{table}_bounds"][key],
                              f"must lie in ({low:g}, {'inf' if high is None else format(high, 'g')})")


def _read_toml(path: Path) -> dict:
    from ..io import read_input_file

    data = read_input_file(path, "config")  # a regular file of at most 4 MiB
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError("config", str(path), f"not UTF-8 text (byte {exc.start}), TOML must be") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("config", str(path), f"not valid TOML: {exc}") from None


def load_config(path=None, overrides: dict | None = None) -> dict:
    """Defaults, overridden by the TOML file ``path`` and then by ``overrides``.

    Raises
    ------
    ConfigError
        Unknown key, wrong type, a value that is not finite or out of range (the
        message names the key, the value and the limit); a path that is missing, a
        directory, unreadable, not UTF-8 or not TOML (key ``--config``).
    """
    cfg = base = defaults()
    obstacles = steps = ()
    layers = []
    if path is not None:  # its robot's URDF, when a path, is relative to the file
        layers.append(_robot_relative_to(_read_toml(Path(path)), Path(path).resolve().parent))
    if overrides:
        layers.append(_robot_relative_to(dict(overrides), Path.cwd()))
    for layer in layers:
        if OBSTACLE in layer:  # an array of tables: a layer that has one replaces the list
            obstacles = parse_obstacles(layer.pop(OBSTACLE))
        if STEP in layer:
            steps = parse_steps(layer.pop(STEP))
        cfg = _merge(cfg, layer)
    if cfg["gait"]["slope_deg"] != 0.0 and (obstacles or any(st.rise_m != 0.0 for st in steps)):
        raise ConfigError("gait.slope_deg", cfg["gait"]["slope_deg"],
                          "a walk on a slope has no [[obstacle]] tables and no stairs ([[step]] rise_m): "
                          "their heights are measured along the vertical, the slope's kernels along its normal")
    given = given_keys(cfg, base)
    resolved, auto = _resolve_auto(cfg)
    return GaitConfig.from_dict(validate(resolved, given, auto), auto, given, obstacles, steps)


def _robot_relative_to(layer: dict, base: Path) -> dict:
    """``layer`` with ``robot.urdf``, when it is a file's path (not a shipped robot's name),
    made absolute from the directory ``base``."""
    robot = layer.get("robot")
    if isinstance(robot, dict) and isinstance(robot.get("urdf"), str) and robot["urdf"] not in SHIPPED_ROBOTS:
        written = robot["urdf"]
        path = (base / Path(written).expanduser()).absolute()
        _check_robot_file(written, path, "" if Path(written).expanduser().is_absolute() else f" (relative to {base})")
        shipped = [n for n in SHIPPED_ROBOTS if os.path.realpath(path) == os.path.realpath(shipped_urdf_path(n))]
        layer = dict(layer, robot=dict(robot, urdf=shipped[0] if shipped else str(path)))  # a shipped file: its name
    return layer


def _validate_robot(cfg: dict) -> None:
    """``robot.urdf``: a shipped robot's name or an existing file (loading it is the model's
    check, with its own errors)."""
    urdf = cfg["robot"]["urdf"]
    if urdf not in SHIPPED_ROBOTS:
        _check_robot_file(urdf, Path(urdf))


def _check_robot_file(written: str, path: Path, note: str = "") -> None:
    """``robot.urdf`` = ``written`` names the file ``path``: refused, named as written, if it is
    a directory or missing (one that is not a regular file is the loader's to refuse, with
    its own reason)."""
    if path.is_dir() or not path.exists():
        raise ConfigError("robot.urdf", written, f"a shipped robot ({', '.join(SHIPPED_ROBOTS)}) or a URDF file; "
                          f"{path} {'is a directory' if path.is_dir() else 'does not exist'}{note}")


#: the array of tables ``[[step]]`` (docs/gait.md, "Walks of several steps"): not in the defaults
STEP = "step"
#: its keys (None: the ``[stair]`` table's value)
_STEP_KEYS = {"rise_m": 0.0, "edge_fraction": None, "margin_m": None, "penalty_unit_mm": None}


def _tables(array: str, value, keys):
    """(``array[i]``, table) of an array of tables ``[[array]]``, each key known (``keys``);
    else ConfigError naming the array or ``array[i].key``."""
    if not (isinstance(value, list) and all(isinstance(v, dict) for v in value)):
        raise ConfigError(array, value, f"must be an array of tables, [[{array}]]")
    for i, table in enumerate(value):
        name = f"{array}[{i}]"
        for key in table:
            if key not in keys:
                raise ConfigError(f"{name}.{key}", table[key], f"unknown key; known keys here: {', '.join(keys)}")
        yield name, table


def parse_steps(value) -> tuple:
    """The :class:`WalkStep` tuple of a ``[[step]]`` array; ConfigError naming
    ``step[i].key``, the value and the rule.  The checks that need the robot and the
    sequence (no two rises in a row, the last step level, the legs' reach) are
    :func:`bip_opt.gait.sequence.walk_specs`'s."""
    out = []
    for name, table in _tables(STEP, value, _STEP_KEYS):
        for key, v in table.items():
            if not (_is_number(v) and math.isfinite(v)):
                raise ConfigError(f"{name}.{key}", v, "must be a finite number")
        fraction, margin, unit = (table.get(k) for k in ("edge_fraction", "margin_m", "penalty_unit_mm"))
        for key in ("edge_fraction", "margin_m", "penalty_unit_mm"):
            if key in table and not table.get("rise_m", 0.0):
                raise ConfigError(f"{name}.{key}", table[key], "describes a stair's edge: only with rise_m != 0")
        if fraction is not None and not 0.0 < fraction < 1.0:
            raise ConfigError(f"{name}.edge_fraction", fraction, "must lie in (0, 1)")
        for key, v in (("margin_m", margin), ("penalty_unit_mm", unit)):
            if v is not None and not v > 0:
                raise ConfigError(f"{name}.{key}", v, "must be > 0")
        out.append(WalkStep(float(table.get("rise_m", 0.0)), *(None if v is None else float(v)
                                                               for v in (fraction, margin, unit))))
    return tuple(out)


#: the array of tables ``[[obstacle]]`` (docs/gait.md, "Obstacles"): not in the defaults
OBSTACLE = "obstacle"
#: its keys and their defaults (None: required)
_OBSTACLE_KEYS = {"step": "cyclic", "x_m": None, "height_m": None, "shape": "box", "margin_m": None,
                  "penalty_unit_mm": 0.2}
#: steps an obstacle may belong to
OBSTACLE_STEPS = ("cyclic",)


def parse_obstacles(value) -> tuple:
    """The :class:`Obstacle` tuple of a ``[[obstacle]]`` array; ConfigError naming
    ``obstacle[i].key``, the value and the rule.  The checks that need the robot and the
    step length (the zone between the feet, the legs' reach) are
    :func:`bip_opt.gait.transitions.check_obstacles`'s."""
    out = []
    for name, table in _tables(OBSTACLE, value, _OBSTACLE_KEYS):
        for key, default in _OBSTACLE_KEYS.items():
            if default is None and key not in table and key != "margin_m":
                raise ConfigError(f"{name}.{key}", None, "is required")
        step, shape = table.get("step", "cyclic"), table.get("shape", "box")
        if step not in OBSTACLE_STEPS and not (isinstance(step, int) and not isinstance(step, bool) and step >= 0):
            raise ConfigError(f"{name}.step", step,
                              f"must be one of {', '.join(map(repr, OBSTACLE_STEPS))} (the cyclic step stands for "
                              "every step of the walk: its obstacle lies between every two footprints) or the index "
                              "i >= 0 of a [[step]] of the walk (its single support lands across it)")
        if shape not in ("box", "bell"):
            raise ConfigError(f"{name}.shape", shape, 'must be "box" or "bell"')
        x = table["x_m"]
        if not (isinstance(x, list) and len(x) == 2 and all(_is_number(v) and math.isfinite(v) for v in x)):
            raise ConfigError(f"{name}.x_m", x, "must be [a, b], two finite numbers (m, the step's frame)")
        if not x[0] < x[1]:
            raise ConfigError(f"{name}.x_m", x, f"a = {x[0]:g} must be below b = {x[1]:g}")
        h = table["height_m"]
        if not (_is_number(h) and math.isfinite(h) and h > 0):
            raise ConfigError(f"{name}.height_m", h, "must be a finite number > 0 (m)")
        m = table.get("margin_m", 0.02 if shape == "box" else 0.0)
        if not (_is_number(m) and math.isfinite(m)):
            raise ConfigError(f"{name}.margin_m", m, "must be a finite number (m)")
        if shape == "box" and not m > 0:
            raise ConfigError(f"{name}.margin_m", m, "must be > 0 (m): the box's zone has shoulders a margin wide")
        if shape == "bell" and not m >= 0:
            raise ConfigError(f"{name}.margin_m", m, "must be >= 0 (m) for a bell: its zone is the bell grown by it")
        unit = table.get("penalty_unit_mm", _OBSTACLE_KEYS["penalty_unit_mm"])
        if not (_is_number(unit) and math.isfinite(unit) and unit > 0):
            raise ConfigError(f"{name}.penalty_unit_mm", unit, "must be a finite number > 0 (mm)")
        out.append(Obstacle(step, (float(x[0]), float(x[1])), float(h), shape, float(m), float(unit)))
    return tuple(out)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# --------------------------------------------------------------------------------------
# the typed configuration
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gait:
    speed_m_s: float
    step_length_m: float
    dsp_fraction: float
    heel_rocker_s: float
    friction_coefficient: float
    min_normal_force_N: float
    hip_travel_centre_m: float
    slope_deg: float = 0.0

    @property
    def slope_rad(self) -> float:
        """The ground's inclination (rad, positive: rising forward; docs/gait.md, "Slopes")."""
        return math.radians(self.slope_deg)

    @property
    def period_s(self) -> float:
        """T = L / V (s)."""
        return self.step_length_m / self.speed_m_s

    @property
    def dsp_duration_s(self) -> float:
        """T_DS = k T (s)."""
        return self.dsp_fraction * self.period_s


@dataclass(frozen=True)
class _HipAndTrunk:
    """Hip position and velocity, trunk angle and rate of a transition (eq. 23)."""

    hip_x_m: float
    hip_y_m: float
    hip_vx_m_s: float
    hip_vy_m_s: float
    trunk_angle_deg: float
    trunk_rate_rad_s: float


@dataclass(frozen=True)
class ToeOff(_HipAndTrunk):
    rear_heel_lift_deg: float
    rear_foot_rate_rad_s: float


@dataclass(frozen=True)
class DecelToeOff(ToeOff):
    """The toe-off that ends the decelerating double support, and that support's duration."""

    dsp_duration_s: float


@dataclass(frozen=True)
class HeelTouch(_HipAndTrunk):
    front_toe_up_deg: float
    front_foot_rate_rad_s: float


@dataclass(frozen=True)
class Standing:
    hip_x_m: float
    hip_y_m: float
    trunk_angle_deg: float
    duration_s: float


@dataclass(frozen=True)
class Limits:
    torque_Nm: float
    rear_knee_max_deg: float
    front_knee_min_deg: float


@dataclass(frozen=True)
class Clearance:
    height_m: float
    mid_sole: bool


@dataclass(frozen=True)
class Stair:
    """``[stair]``: the stair of ``bip-opt step stair`` (docs/gait.md, "Stairs").

    Attributes
    ----------
    rise_m : float
        Its height above the ground before it (m); < 0 a step down.
    edge_fraction : float
        Where its edge lies between the stance foot's tip (0) and the landing heel (1)
        of the step onto it.
    margin_m : float
        How far the swing sole keeps from the riser's face and above the edge (m).
    penalty_unit_mm : float
        The unit of the edge's violation in psi_S (mm), as an obstacle's.
    heel_touch_hip_dy_m, toe_off_hip_dy_m : float or "auto"
        The hip's height at the heel-touch onto the stair and at the toe-off on it,
        from the level tables' ``hip_y_m`` (m); "auto":
        :func:`bip_opt.gait.transitions.stair_hip_shifts`.
    """

    rise_m: float
    edge_fraction: float
    margin_m: float
    penalty_unit_mm: float
    heel_touch_hip_dy_m: float | str
    toe_off_hip_dy_m: float | str


@dataclass(frozen=True)
class WalkStep:
    """One ``[[step]]``: the ground a cyclic step of ``bip-opt walk --steps N`` lands on
    (docs/gait.md, "Walks of several steps").

    Attributes
    ----------
    rise_m : float
        The height of the footprint its single support lands on above its stance
        footprint's (m): a stair's edge lies in that gap where it is not 0.
    edge_fraction, margin_m, penalty_unit_mm : float or None
        The edge's, as in ``[stair]`` (None: the ``[stair]`` table's).
    """

    rise_m: float = 0.0
    edge_fraction: float | None = None
    margin_m: float | None = None
    penalty_unit_mm: float | None = None

    def stair(self, default: Stair) -> Stair:
        """The ``[stair]`` table of this step's edge: its own values, the others (and the hip
        shifts) ``default``'s."""
        pick = lambda v, d: d if v is None else v  # noqa: E731
        return Stair(self.rise_m, pick(self.edge_fraction, default.edge_fraction), pick(self.margin_m, default.margin_m),
                     pick(self.penalty_unit_mm, default.penalty_unit_mm), default.heel_touch_hip_dy_m,
                     default.toe_off_hip_dy_m)

    def gave(self, key: str) -> bool:
        """Whether the ``[[step]]`` table gave ``key`` (else it is the ``[stair]`` table's)."""
        return key == "rise_m" or getattr(self, key, None) is not None


@dataclass(frozen=True)
class Obstacle:
    """One ``[[obstacle]]``: an exclusion zone on the ground of a step (docs/gait.md).

    Attributes
    ----------
    step : str or int
        The step it belongs to: "cyclic" (it lies between every two footprints), or the
        index i of a ``[[step]]`` of ``bip-opt walk`` (the gap its single support lands
        across, in the frame of its stance foot).
    x_m : (float, float)
        [a, b] on the ground in the step's frame (origin at the stance foot's tip), m.
    height_m : float
        h (m).
    shape : {"box", "bell"}
        A box [a, b] x [0, h] with a margin, or the bell (27) on (a, b).
    margin_m : float
        The zone's margin (m): a box's (> 0), a bell's (>= 0, 0 by default).
    penalty_unit_mm : float
        The unit of the zone's violation in psi_S (mm; the clearance curve's is
        ``weights.clearance_unit_mm``): docs/gait.md, "Obstacles".
    """

    step: str | int
    x_m: tuple
    height_m: float
    shape: str
    margin_m: float
    penalty_unit_mm: float = 0.2

    def zone(self, label: str = ""):
        """The :class:`bip_opt.terrain.Zone` of this obstacle in its step's frame."""
        from ..terrain import Zone

        return Zone(self.shape, self.x_m[0], self.x_m[1], self.height_m, self.margin_m, corners=True, label=label,
                    unit=1e-3 * self.penalty_unit_mm)


@dataclass(frozen=True)
class Weights:
    D_tau: float
    D_lambda: float
    joint_unit_deg: float
    clearance_unit_mm: float
    closure_unit_mm: float


@dataclass(frozen=True)
class Solver:
    paper_level: float
    closure: str
    closure_levels: tuple
    scheme: str
    nodes: int
    tol: float
    newton_tol: float
    drift_tol_rad: float
    max_nodes: int
    direct: str
    nlp_intervals: int
    nlp_max_intervals: int


def _bounds_class(name: str, keys: tuple, doc: str):
    """A frozen table of [low, high] pairs, one per free value (--optimize-transitions)."""
    return dataclasses.make_dataclass(name, [(k, tuple) for k in keys], frozen=True, namespace={"__doc__": doc})


_HIP_AND_TRUNK = tuple(f.name for f in dataclasses.fields(_HipAndTrunk))
ToeOffBounds = _bounds_class("ToeOffBounds", _HIP_AND_TRUNK + ("rear_heel_lift_deg", "rear_foot_rate_rad_s"),
                             "[low, high] of each free value of a toe-off.")
HeelTouchBounds = _bounds_class("HeelTouchBounds", _HIP_AND_TRUNK + ("front_toe_up_deg",),
                                "[low, high] of each free value of the heel-touch (the foot's rate stays 0: "
                                "impactless).")
DecelToeOffBounds = _bounds_class("DecelToeOffBounds", tuple(f.name for f in dataclasses.fields(ToeOffBounds))
                                  + ("dsp_duration_s",),
                                  "[low, high] of each free value of the decelerated toe-off and of its double "
                                  "support's duration.")
StandingBounds = _bounds_class("StandingBounds", ("hip_x_m", "hip_y_m", "trunk_angle_deg", "duration_s"),
                               "[low, high] of each free value of a standing posture and of its step's duration.")
GaitBounds = _bounds_class("GaitBounds", ("dsp_fraction", "heel_rocker_s"),
                           "[low, high] of the cyclic step's double-support fraction k and heel rocker epsilon "
                           "(V and L fixed: T_DS = k L / V, T_SS = (1 - k) L / V).")


@dataclass(frozen=True)
class Robot:
    """The robot: ``urdf`` a shipped robot's name or a URDF file's absolute path."""

    urdf: str

    @property
    def urdf_path(self) -> Path:
        """The URDF file (a shipped robot's under ``robots/``)."""
        return robot_urdf_path(self.urdf)


@dataclass(frozen=True)
class Optimize:
    """Settings of --optimize-transitions (docs/ocp.md)."""

    max_iterations: int
    gtol: float
    max_step: float
    central_differences: int
    perturbations: int
    perturbation_size: float
    seed: int
    closure: str
    ends_start: str
    presolve: str


@dataclass(frozen=True)
class Simulation:
    """Settings of ``bip-opt simulate`` (bip_opt.sim, docs/simulation.md)."""

    timestep_s: float
    contact_timeconst_s: float
    contact_dampratio: float
    sphere_radius_m: float
    kp_Nm_rad: float
    kd_Nms_rad: float


@dataclass(frozen=True)
class GaitConfig:
    """The whole configuration, one frozen dataclass per TOML table (units in the names)."""

    robot: Robot
    gait: Gait
    toe_off: ToeOff
    heel_touch: HeelTouch
    start: Standing
    decel_toe_off: DecelToeOff
    stop: Standing
    limits: Limits
    clearance: Clearance
    stair: Stair
    weights: Weights
    solver: Solver
    gait_bounds: GaitBounds
    toe_off_bounds: ToeOffBounds
    heel_touch_bounds: HeelTouchBounds
    start_bounds: StandingBounds
    decel_toe_off_bounds: DecelToeOffBounds
    stop_bounds: StandingBounds
    optimize: Optimize
    simulation: Simulation
    #: "table.key" of the values given as "auto" (resolved to numbers, docs/gait.md)
    auto: frozenset = frozenset()
    #: "table.key" of the values the user set (a file, overrides, a trial point of the
    #: optimization): the keys that messages about rules tying several keys name (:func:`blame`)
    #: (not part of the configuration: two configurations of the same values are equal)
    given: frozenset = dataclasses.field(default=frozenset(), compare=False)
    #: the ``[[obstacle]]`` tables (:class:`Obstacle`)
    obstacles: tuple = ()
    #: the ``[[step]]`` tables (:class:`WalkStep`)
    steps: tuple = ()

    @classmethod
    def from_dict(cls, d: dict, auto=frozenset(), given=frozenset(), obstacles=None, steps=None) -> "GaitConfig":
        """From the validated nested dict (every table and key present; ``obstacle`` and
        ``step``, the lists of :meth:`to_dict`, or ``obstacles`` and ``steps``, tuples of
        :class:`Obstacle` and :class:`WalkStep`)."""
        if obstacles is None:
            obstacles = parse_obstacles(d.get(OBSTACLE, [])) if d.get(OBSTACLE) else ()
        if steps is None:
            steps = parse_steps([{k: v for k, v in s.items() if v is not None} for s in d[STEP]]) if d.get(STEP) else ()
        tables = {"auto": frozenset(auto), "given": frozenset(given), "obstacles": tuple(obstacles),
                  "steps": tuple(steps)}
        for f in dataclasses.fields(cls):
            if f.name in tables:
                continue
            sub = TABLES[f.name]
            values = dict(d[f.name])
            for key, v in values.items():
                if isinstance(v, list):
                    values[key] = tuple(v)
            tables[f.name] = sub(**values)
        return cls(**tables)

    def to_dict(self) -> dict:
        """Nested plain dict (lists for tuples), e.g. for summary.json."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name in ("auto", "given", "obstacles", "steps"):
                continue
            table = dataclasses.asdict(getattr(self, f.name))
            out[f.name] = {k: list(v) if isinstance(v, tuple) else v for k, v in table.items()}
        if self.obstacles:  # the array of tables; absent when empty (as before it existed)
            out[OBSTACLE] = [{k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(o).items()}
                             for o in self.obstacles]
        if self.steps:  # likewise
            out[STEP] = [{k: v for k, v in dataclasses.asdict(s).items() if v is not None} for s in self.steps]
        return out

    def table(self, name: str):
        """A table by its TOML name (``cfg.table("toe_off")``)."""
        return getattr(self, name)


#: the configuration's tables by name: their frozen dataclasses
TABLES = {"robot": Robot, "gait": Gait, "toe_off": ToeOff, "heel_touch": HeelTouch, "start": Standing,
          "decel_toe_off": DecelToeOff, "stop": Standing, "limits": Limits, "clearance": Clearance, "stair": Stair,
          "weights": Weights, "solver": Solver, "gait_bounds": GaitBounds, "toe_off_bounds": ToeOffBounds,
          "heel_touch_bounds": HeelTouchBounds, "start_bounds": StandingBounds,
          "decel_toe_off_bounds": DecelToeOffBounds, "stop_bounds": StandingBounds, "optimize": Optimize,
          "simulation": Simulation}


def with_values(cfg: GaitConfig, values: dict) -> GaitConfig:
    """The configuration with ``values`` ({"table.key": number}) set, no longer "auto";
    the other "auto" values resolved again (one may follow a value set here, as
    decel_toe_off.hip_x_m follows heel_touch.hip_x_m), everything validated again."""
    d = cfg.to_dict()
    d.pop(OBSTACLE, None)
    d.pop(STEP, None)
    for name, v in values.items():
        table, key = name.split(".")
        d[table][key] = float(v)
    for name in cfg.auto - set(values):
        table, key = name.split(".")
        d[table][key] = AUTO
    resolved, auto = _resolve_auto(d)
    given = cfg.given | frozenset(values)
    return GaitConfig.from_dict(validate(resolved, given, auto), auto, given, cfg.obstacles, cfg.steps)


def to_toml(cfg: GaitConfig, header: str = "") -> str:
    """TOML text of a configuration; :func:`load_config` of it gives ``cfg`` back (an
    "auto" value is written "auto", with the number it stands for in a comment)."""
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    d = cfg.to_dict()
    obstacles = d.pop(OBSTACLE, [])
    steps = d.pop(STEP, [])
    for section, table in d.items():
        lines.append(f"\n[{section}]")
        for key, value in table.items():
            if f"{section}.{key}" in cfg.auto:
                lines.append(f'{key} = "{AUTO}"' + (f"  # {value!r}" if value != AUTO else ""))
            else:
                lines.append(f"{key} = {_toml_value(value)}")
    for name, tables in ((OBSTACLE, obstacles), (STEP, steps)):
        for table in tables:
            lines.append(f"\n[[{name}]]")
            lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)
