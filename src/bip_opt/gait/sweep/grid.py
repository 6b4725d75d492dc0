"""The grid of a gait map: its axes (V, L, k) parsed from the command line or a ``[sweep]``
table, the :class:`SweepGrid`, and each :class:`Point` with its configuration and phase
specs, or why it is out of reach before any solving.
"""

from __future__ import annotations

import copy
import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ConfigError, ParameterError
from ...urdf import SHIPPED_ROBOTS
from ..config import GaitConfig, load_config
from ..sequence import cyclic_step_specs


#: the grid's keys in the ``[sweep]`` table and in the configuration's ``[gait]`` table
AXES = ("speed_m_s", "step_length_m", "dsp_fraction")


# --------------------------------------------------------------------------------------
# the grid
# --------------------------------------------------------------------------------------
_LIMITS = {
    "speed_m_s": (lambda v: v > 0, "must be > 0 (m/s)"),
    "step_length_m": (lambda v: v > 0, "must be > 0 (m)"),
    "dsp_fraction": (lambda v: 0 < v < 1, "must lie in (0, 1)"),
}


def _clean_axis(values, axis: str, key: str, given) -> tuple:
    """Sorted distinct values of ``axis`` rounded to 1e-9 (so that ids and identities are stable)."""
    ok, limit = _LIMITS[axis]
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(key, given, f"every value must be a finite number, got {v!r}")
        if not ok(v):
            raise ConfigError(key, given, f"{limit}, got {v!r}")
        out.append(round(float(v), 9))
    if not out:
        raise ConfigError(key, given, "no values")
    return tuple(sorted(set(out)))


def parse_axis(text: str, axis: str, key: str | None = None) -> tuple:
    """Values of one grid axis from ``START:STOP:COUNT`` (COUNT values from START to STOP,
    both included), a number, or comma-separated numbers.

    Parameters
    ----------
    text : str
        E.g. ``"0.5:1.0:6"``, ``"0.75"``, ``"0.4,0.45,0.5"``.
    axis : str
        One of :data:`AXES`.
    key : str, optional
        Named in errors (``--speed``, ``sweep.speed_m_s``); default ``axis``.

    Returns
    -------
    tuple of float
        Sorted, distinct, rounded to 1e-9.

    Raises
    ------
    ConfigError
        Not of one of these forms, COUNT not an integer >= 1, a value out of range
        (V > 0 m/s, L > 0 m, 0 < k < 1).
    """
    key = key or axis
    s = str(text).strip()
    form = "expected START:STOP:COUNT (e.g. 0.5:1.0:6), a number or comma-separated numbers"
    try:
        parts = [float(x) for x in s.split(":")] if ":" in s else None
        values = [float(x) for x in s.split(",")] if parts is None else None
    except ValueError:
        raise ConfigError(key, text, form) from None
    if parts is not None:
        if len(parts) != 3:
            raise ConfigError(key, text, form)
        start, stop, count = parts
        if not (count >= 1 and count == int(count)):
            raise ConfigError(key, text, f"COUNT must be an integer >= 1, got {s.split(':')[2].strip()}")
        if count == 1 and start != stop:
            raise ConfigError(key, text, "COUNT = 1 with START != STOP: give one number instead")
        values = np.linspace(start, stop, int(count)).tolist()
    return _clean_axis(values, axis, key, text)


def _axis_from_toml(value, axis: str) -> tuple:
    key = f"sweep.{axis}"
    if isinstance(value, str):
        return parse_axis(value, axis, key)
    if isinstance(value, list):
        return _clean_axis(value, axis, key, value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return _clean_axis([value], axis, key, value)
    raise ConfigError(key, value, 'must be "START:STOP:COUNT", a number or a list of numbers')


def load_sweep_file(path) -> dict:
    """The axes of a sweep file: a TOML file holding a ``[sweep]`` table only, with any of
    ``speed_m_s``, ``step_length_m``, ``dsp_fraction``, each ``"START:STOP:COUNT"``, a
    number or a list of numbers.

    Returns
    -------
    dict
        Axis name -> tuple of float (only the axes the file gives).

    Raises
    ------
    ConfigError
        Missing, unreadable or invalid file (key ``--sweep``), another table, an unknown
        key or a bad value (key ``sweep.<name>``).
    """
    from ...io import read_input_file

    p = Path(path)
    raw = read_input_file(p, "sweep_file")  # a regular file of at most 4 MiB
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError("sweep_file", str(p), f"not valid UTF-8 TOML: {exc}") from None
    other = sorted(set(data) - {"sweep"})
    if other or not isinstance(data.get("sweep"), dict):
        raise ParameterError("sweep_file", str(p), "must hold a [sweep] table and nothing else"
                             + (f" (found {', '.join(other)}; gait settings go in the configuration)" if other else ""))
    table = data["sweep"]
    unknown = sorted(set(table) - set(AXES))
    if unknown:
        raise ConfigError(f"sweep.{unknown[0]}", table[unknown[0]], f"unknown key; known keys: {', '.join(AXES)}")
    return {k: _axis_from_toml(v, k) for k, v in table.items()}


@dataclass(frozen=True)
class SweepGrid:
    """The values of V (m/s), L (m) and k (-) whose every combination is a point."""

    speed_m_s: tuple
    step_length_m: tuple
    dsp_fraction: tuple

    @classmethod
    def make(cls, cfg: GaitConfig, **axes) -> "SweepGrid":
        """The grid of ``axes`` (name -> values; None or absent: the configuration's one
        value), e.g. ``SweepGrid.make(cfg, speed_m_s=(0.5, 0.75), step_length_m=(0.4, 0.5))``."""
        unknown = sorted(set(axes) - set(AXES))
        if unknown:
            raise ConfigError(unknown[0], axes[unknown[0]], f"unknown grid axis; known: {', '.join(AXES)}")
        vals = {}
        for name in AXES:
            v = axes.get(name)
            vals[name] = _clean_axis([getattr(cfg.gait, name)] if v is None else list(v), name, name, v)
        return cls(**vals)

    @property
    def size(self) -> int:
        return len(self.speed_m_s) * len(self.step_length_m) * len(self.dsp_fraction)

    def values(self) -> list:
        """(V, L, k) of every point, k slowest, then V, then L."""
        return [(V, L, k) for k in self.dsp_fraction for V in self.speed_m_s for L in self.step_length_m]

    def scales(self) -> tuple:
        """The grid step of each axis (smallest gap; 1 for an axis of one value)."""
        def step(v):
            return min(b - a for a, b in zip(v, v[1:])) if len(v) > 1 else 1.0
        return (step(self.speed_m_s), step(self.step_length_m), step(self.dsp_fraction))

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in AXES}


def point_id(V: float, L: float, k: float) -> str:
    """The point's name, e.g. ``V0.75_L0.5_k0.25`` (also its folder under ``points/``)."""
    return f"V{V:.9g}_L{L:.9g}_k{k:.9g}"


# --------------------------------------------------------------------------------------
# the configuration of a sweep and of its points
# --------------------------------------------------------------------------------------
def user_settings(cfg: GaitConfig) -> dict:
    """The configuration as the user gave it: every value, with ``"auto"`` where it follows
    the gait (what :func:`bip_opt.gait.config.to_toml` writes), as a nested dict."""
    d = cfg.to_dict()
    for name in cfg.auto:
        section, key = name.split(".")
        d[section][key] = "auto"
    return d


def sweep_identity(cfg: GaitConfig) -> dict:
    """What every point of a sweep shares: :func:`user_settings` without V, L and k, and
    without the ``[simulation]`` and ``[stair]`` tables (``bip-opt simulate``'s settings and
    ``bip-opt step stair``'s stair take no part in the cyclic step's solve: a sweep
    directory made before the tables existed, or with other values in them, holds the
    same solutions)."""
    d = user_settings(cfg)
    for key in AXES:
        d["gait"].pop(key)
    d.pop("simulation", None)
    d.pop("stair", None)
    if cfg.robot.urdf not in SHIPPED_ROBOTS:  # a user's URDF: its contents, not only its path (one edited in place
        # is another robot); a shipped robot is its name (directories made before the table held BIP's)
        d["robot"]["sha256"] = hashlib.sha256(cfg.robot.urdf_path.read_bytes()).hexdigest()
    return d


@dataclass(frozen=True)
class Point:
    """A grid point: its values, and its configuration and phase specs, or why it is infeasible."""

    id: str
    speed_m_s: float
    step_length_m: float
    dsp_fraction: float
    cfg: GaitConfig | None
    specs: tuple | None
    infeasible: str | None = None

    @property
    def values(self) -> tuple:
        return (self.speed_m_s, self.step_length_m, self.dsp_fraction)


def build_point(bip, settings: dict, V: float, L: float, k: float) -> Point:
    """The point (V, L, k) of the configuration ``settings`` (:func:`user_settings`):
    loaded and validated, its transition postures built; a :class:`ConfigError` there
    makes it infeasible, with the error's text."""
    over = copy.deepcopy(settings)
    over["gait"].update(speed_m_s=V, step_length_m=L, dsp_fraction=k)
    pid = point_id(V, L, k)
    try:
        cfg = load_config(overrides=over)
        specs = tuple(cyclic_step_specs(bip, cfg))
    except ConfigError as exc:
        return Point(pid, V, L, k, None, None, str(exc))
    return Point(pid, V, L, k, cfg, specs)
