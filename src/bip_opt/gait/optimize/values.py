"""The free transition values: which keys are free, their bounds, the scaled values z in
[0, 1] the search moves, and the configuration at given values."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError
from ..config import with_values as config_with_values
from .settings import FREE_KEYS, TIMING_KEYS


@dataclass(frozen=True)
class FreeParameter:
    """One free transition value: ``section.key`` within [lo, hi] (units of the key)."""

    section: str
    key: str
    lo: float
    hi: float

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    @property
    def span(self) -> float:
        return self.hi - self.lo


def free_parameters(cfg, sections) -> tuple:
    """The free values of the transition tables ``sections`` (a range with low < high).
    Raises ConfigError where none is free, or where a duration is free (TIMING_KEYS) with
    ``optimize.closure`` other than "exact"."""
    out = []
    for section in sections:
        bounds = cfg.table(f"{section}_bounds")
        for key in FREE_KEYS[section]:
            lo, hi = getattr(bounds, key)
            if hi > lo:
                out.append(FreeParameter(section, key, float(lo), float(hi)))
    if not out:
        raise ConfigError(f"{sections[0]}_bounds", None, "no free transition value: every range has low = high")
    timing = [p.name for p in out if p.name in TIMING_KEYS]
    if timing and cfg.optimize.closure != "exact":
        raise ConfigError("optimize.closure", cfg.optimize.closure,
                          f"must be \"exact\" where a duration is free ({', '.join(timing)}): with the penalty "
                          "closure the Hamiltonian's gradient in the heel rocker was measured 33 % off a central "
                          "difference of J*, against 2 % with the exact closure (docs/ocp.md, \"Free timing\")")
    return tuple(out)


def current_values(cfg, params) -> np.ndarray:
    """The configured values of ``params``, each checked within its range (ConfigError); a
    value within 1e-12 of the range outside it is on its bound (round-off: the decelerating
    double support's "auto" k L / V at the bound of its range, :func:`scaled_values`)."""
    vals = np.array([getattr(cfg.table(p.section), p.key) for p in params], dtype=float)
    for p, v in zip(params, vals):
        tol = 1e-12 * max(p.span, abs(p.lo), abs(p.hi))
        if not p.lo - tol <= v <= p.hi + tol:
            raise ConfigError(p.name, float(v), f"outside its range {p.section}_bounds.{p.key} = "
                              f"[{p.lo:g}, {p.hi:g}], where --optimize-transitions starts from it")
    return vals


def bounds_arrays(params) -> tuple:
    """(low, high - low) of ``params`` as arrays."""
    return np.array([p.lo for p in params]), np.array([p.span for p in params])


def scaled_values(params, values) -> np.ndarray:
    """z = (value - low) / (high - low), within 1e-12 of a bound taken on it."""
    lo, span = bounds_arrays(params)
    return on_bounds((np.asarray(values, dtype=float) - lo) / span)


def on_bounds(z) -> np.ndarray:
    """``z`` with the entries within 1e-12 of 0 or 1 set to the bound (round-off of a step
    that ends on a bound must not free the value)."""
    z = np.asarray(z, dtype=float)
    return np.where(np.isclose(z, 0.0, atol=1e-12), 0.0, np.where(np.isclose(z, 1.0, atol=1e-12), 1.0, z))


def with_values(cfg, params, values):
    """The configuration with the free values set (:func:`bip_opt.gait.config.with_values`)."""
    return config_with_values(cfg, {p.name: float(v) for p, v in zip(params, values)})


def start_config(cfg, sections, values: dict):
    """The configuration at which a search of ``sections`` starts from the optimized values
    of another gait (a neighbouring point of a map): each free value of ``cfg`` set to its
    entry in ``values`` (name -> value, as :func:`free_parameters` names it), clipped to its
    own range; values not in ``values`` stay as configured."""
    params = free_parameters(cfg, sections)
    chosen = {p.name: float(np.clip(values[p.name], p.lo, p.hi)) for p in params if p.name in values}
    return config_with_values(cfg, chosen)
