"""Loading a results directory for the viewers, with one-line errors."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BipOptError
from ..io import read_results

#: Arrays the viewers read from each phase file.
NEEDED = ("t", "theta", "theta_dot", "tau_paper", "joint_rates", "contact_rear", "contact_front")


def robot_urdf(config) -> Path:
    """The URDF a configuration dict (summary.json's ``config``, a sweep manifest's
    ``configuration``) names; BIP's when it names none (written before it could)."""
    from ..urdf import default_urdf_path, robot_urdf_path

    urdf = ((config or {}).get("robot") or {}).get("urdf")
    return robot_urdf_path(urdf) if isinstance(urdf, str) else default_urdf_path()


@dataclass
class Results:
    """A results directory in memory.

    Attributes
    ----------
    directory : pathlib.Path
    summary : dict
        summary.json.
    phases : list of dict
        Phase files in sequence order (see :mod:`bip_opt.io`).
    """

    directory: Path
    summary: dict
    phases: list

    @property
    def t_start(self) -> float:
        return float(min(p["t"][0] for p in self.phases))

    @property
    def t_end(self) -> float:
        return float(max(p["t"][-1] for p in self.phases))

    @property
    def slope_rad(self) -> float:
        """The ground's inclination (rad, ``gait.slope_deg`` of summary.json's configuration;
        0 for level ground and for results written before slopes)."""
        try:
            return float(np.radians(float((self.summary.get("config") or {})["gait"]["slope_deg"])))
        except (KeyError, TypeError, ValueError):
            return 0.0

    @property
    def robot_urdf(self) -> Path:
        """The robot's URDF (``robot.urdf`` of summary.json's configuration; BIP's for results
        written before the configuration named its robot)."""
        return robot_urdf(self.summary.get("config"))

    def model(self):
        """The robot's model (level ground: the viewers turn the drawing by the slope)."""
        from ..model import BipModel

        return BipModel(self.robot_urdf)

    def clearance(self):
        """(h, L) of the clearance bell curve in m, or None if the summary lacks them."""
        cfg = self.summary.get("config") or {}
        try:
            h = float(cfg["clearance"]["height_m"])
            L = float(cfg["gait"]["step_length_m"])
        except (KeyError, TypeError, ValueError):
            return None
        return (h, L) if h > 0 and L > 0 else None

    def clearance_interval(self, name: str):
        """(a, b) of phase ``name``'s clearance curve (27) in its frame (m), from summary.json's
        ``clearance_curve``; None if the summary lacks it (results written before it had it)."""
        c = self._clearance_curve(name)
        return None if c is None else (float(c["a_m"]), float(c["b_m"]))

    def ground_levels(self, name: str) -> tuple[float, float]:
        """The ground's heights (m, phase frame) at the ends of phase ``name``'s clearance
        curve: a stair's single supports; (0, 0) on level ground."""
        c = self._clearance_curve(name) or {}
        y0, y1 = c.get("levels_m", (0.0, 0.0))
        return float(y0), float(y1)

    def _clearance_curve(self, name: str):
        for p in self.summary.get("phases", []):
            if p.get("name") == name and isinstance(p.get("clearance_curve"), dict):
                return p["clearance_curve"]
        return None

    def ground_segments(self, x_min: float, x_max: float) -> list:
        """(x0, x1, y) of the ground's levels between ``x_min`` and ``x_max`` (m, the walk's
        frame): one at 0 on level ground; each stair's edge (a ledge zone, seen from either of
        its single supports) starts the next level."""
        edges = {}
        for ph in self.phases:
            ox, oy = float(ph.get("origin_x", 0.0)), float(ph.get("origin_y", 0.0))
            for z in self.obstacles(ph.get("name", "")):
                if z["shape"] == "ledge":
                    y0, y1 = (float(v) + oy for v in z["levels_m"])
                    edges[round(z["a_m"] + ox, 9)] = (y0, y1)
        out, x, y = [], x_min, 0.0
        for e in sorted(edges):
            out.append((x, e, edges[e][0]))
            x, y = e, edges[e][1]
        return out + [(x, x_max, y)]

    def obstacles(self, name: str) -> list[dict]:
        """The obstacle zones of phase ``name`` (summary.json's ``obstacles``: each ``zone``
        in the phase frame, m), [] if it has none."""
        for p in self.summary.get("phases", []):
            if p.get("name") == name:
                return [o["zone"] for o in p.get("obstacles") or [] if isinstance(o, dict) and "zone" in o]
        return []

    @property
    def not_converged(self) -> list[str]:
        """Names of the phases that summary.json reports as not converged, in sequence order."""
        return [p.get("name", "?") for p in self.summary.get("phases", []) if p.get("converged") is False]

    @property
    def not_indirect(self) -> dict:
        """Phase name -> what its motion is, for the phases whose motion is not the maximum
        principle's (summary.json's ``solution``: "direct NLP", "feasibility NLP")."""
        return {p.get("name", "?"): p["solution"] for p in self.summary.get("phases", [])
                if p.get("solution", "indirect") != "indirect"}

    def flag(self, names) -> str:
        """Title suffix of a figure that shows the phases ``names``: "" if they all converged,
        " — NOT CONVERGED" for one phase, " — NOT CONVERGED: a, b" for several; then, for a
        phase whose motion is an NLP's, " (direct NLP)" or " (feasibility NLP: a)"."""
        names = list(names)
        bad = [n for n in self.not_converged if n in names]
        if not bad:
            return ""
        out = " — NOT CONVERGED" if len(names) == 1 else f" — NOT CONVERGED: {', '.join(bad)}"
        kinds = {}
        for n, what in self.not_indirect.items():
            if n in bad:
                kinds.setdefault(what, []).append(n)
        for what, ns in kinds.items():
            out += f" ({what})" if len(names) == 1 else f" ({what}: {', '.join(ns)})"
        return out


def load(directory) -> Results:
    """Read and check a results directory.

    Raises
    ------
    BipOptError
        Missing directory or files, unreadable files, missing or inconsistent arrays.
    """
    d = Path(directory)
    try:
        summary, phases = read_results(d)
    except BipOptError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        # np.load / json raise these for truncated or foreign files
        raise BipOptError(f"cannot read results directory {d}: {exc}") from None
    if not phases:
        raise BipOptError(f"results directory {d} lists no phases in summary.json")
    for p in phases:
        missing = [k for k in NEEDED if k not in p]
        if missing:
            raise BipOptError(f"phase {p.get('name', '?')!r} in {d}: missing arrays {missing}")
        n = p["t"].shape[0]
        if n < 2:
            raise BipOptError(f"phase {p['name']!r} in {d}: needs at least 2 time samples, has {n}")
        if p["theta"].shape != (n, 7):
            raise BipOptError(f"phase {p['name']!r} in {d}: theta has shape {p['theta'].shape}, expected ({n}, 7)")
        if not np.all(np.isfinite(p["theta"])):
            raise BipOptError(f"phase {p['name']!r} in {d}: theta has non-finite values")
    return Results(d, summary, phases)


def check_playable(res: Results) -> None:
    """Refuse a results directory that cannot be played as one sequence (``bip-opt
    simulate``, ``bip-opt export``): a phase that did not converge, two phases of one kind
    in a row, a phase without torques.  Before any work."""
    bad = res.not_converged
    if bad:
        raise BipOptError(f"{res.directory}: phases {bad} did not converge (summary.json); "
                          "only a converged run is simulated or exported")
    kinds = [p["kind"] for p in res.phases]
    for a, b in zip(kinds, kinds[1:]):
        if a == b:
            raise BipOptError(f"{res.directory}: two {a} phases follow each other; a sequence "
                              "alternates single and double supports")
    for p in res.phases:
        if "tau" not in p or p["tau"].shape != (p["t"].shape[0], 6):
            raise BipOptError(f"{res.directory}: phase {p['name']!r} has no torques (tau)")
