"""Gait configuration: one TOML file, validated before any solving.

The shipped ``bip_opt/data/default_gait.toml`` is both the defaults and the schema: a
user file overrides any subset of its keys; a key it does not have, or a value of
another type, is an error naming the key.  Ranges are checked here too; postures that
cannot be reached are checked where they are built (:mod:`bip_opt.gait.transitions`).
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib.resources import files
from pathlib import Path

from ..errors import ConfigError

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
            raise ConfigError(name, val, f"unknown key; known keys here: {', '.join(sorted(base))}")
        ref = base[key]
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


def _positive(cfg, section, key):
    v = cfg[section][key]
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"{section}.{key}", v, "must be > 0")


def _check_finite(cfg: dict) -> None:
    """Every number of the configuration, list entries included, is finite (TOML has nan, inf)."""
    for section, table in cfg.items():
        for key, v in table.items():
            values = v if isinstance(v, list) else [v]
            for i, x in enumerate(values):
                if isinstance(x, float) and not math.isfinite(x):
                    where = f"entry {i} is {x}: " if isinstance(v, list) else ""
                    raise ConfigError(f"{section}.{key}", v, f"{where}must be finite")


def validate(cfg: dict) -> dict:
    """Range checks; returns ``cfg``. Raises :class:`ConfigError`."""
    _check_finite(cfg)
    g = cfg["gait"]
    for key in ("speed_m_s", "step_length_m", "friction_coefficient"):
        _positive(cfg, "gait", key)
    if not g["min_normal_force_N"] >= 0.0:
        raise ConfigError("gait.min_normal_force_N", g["min_normal_force_N"], "must be >= 0")
    if not 0.0 < g["dsp_fraction"] < 1.0:
        raise ConfigError("gait.dsp_fraction", g["dsp_fraction"], "must lie in (0, 1)")
    T = g["step_length_m"] / g["speed_m_s"]
    T_ds = g["dsp_fraction"] * T
    if not 0.0 < g["heel_rocker_s"] < T_ds:
        raise ConfigError(
            "gait.heel_rocker_s", g["heel_rocker_s"],
            f"must lie in (0, T_DS) = (0, {T_ds:.4f}) s (T_DS = dsp_fraction * step_length / speed)",
        )
    _positive(cfg, "limits", "torque_Nm")
    lim = cfg["limits"]
    if not 0.0 < lim["rear_knee_max_deg"] <= 180.0:
        raise ConfigError("limits.rear_knee_max_deg", lim["rear_knee_max_deg"], "must lie in (0, 180]")
    if not -180.0 <= lim["front_knee_min_deg"] < 0.0:
        raise ConfigError("limits.front_knee_min_deg", lim["front_knee_min_deg"], "must lie in [-180, 0)")
    if cfg["clearance"]["height_m"] < 0.0:
        raise ConfigError("clearance.height_m", cfg["clearance"]["height_m"], "must be >= 0")
    for key in ("D_tau", "D_lambda", "joint_unit_deg", "clearance_unit_mm", "closure_unit_mm"):
        _positive(cfg, "weights", key)
    s = cfg["solver"]
    _positive(cfg, "solver", "paper_level")
    cl = s["closure_levels"]
    if (any(not math.isfinite(v) for v in cl) or any(b <= a for a, b in zip(cl, cl[1:]))
            or any(v <= s["paper_level"] for v in cl)):
        raise ConfigError("solver.closure_levels", cl,
                          f"must be finite, increasing and above solver.paper_level = {s['paper_level']}")
    if not (isinstance(s["nodes"], int) and 5 <= s["nodes"] <= s["max_nodes"]):
        raise ConfigError("solver.nodes", s["nodes"], f"must be an integer in [5, max_nodes = {s['max_nodes']}]")
    _positive(cfg, "solver", "tol")
    for section in ("start", "stop"):
        _positive(cfg, section, "duration_s")
    return cfg


def _read_toml(path: Path) -> dict:
    if not path.exists():
        raise ConfigError("--config", str(path), "file not found")
    if path.is_dir():
        raise ConfigError("--config", str(path), "is a directory, expected a TOML file")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError("--config", str(path), f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError("--config", str(path), f"not UTF-8 text (byte {exc.start}), TOML must be") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("--config", str(path), f"not valid TOML: {exc}") from None


def load_config(path=None, overrides: dict | None = None) -> dict:
    """Defaults, overridden by the TOML file ``path`` and then by ``overrides``.

    Raises
    ------
    ConfigError
        Unknown key, wrong type, a value that is not finite or out of range (the
        message names the key, the value and the limit); a path that is missing, a
        directory, unreadable, not UTF-8 or not TOML (key ``--config``).
    """
    cfg = defaults()
    if path is not None:
        cfg = _merge(cfg, _read_toml(Path(path)))
    if overrides:
        cfg = _merge(cfg, overrides)
    return validate(cfg)
