"""The checks at the optimum (:func:`optimality_checks`): the costate gradient against a
central difference of J*, and random perturbations, solved as one batch; their points offered
as spare work while the search solves (:func:`check_spares`)."""

from __future__ import annotations

import time

import numpy as np

from ...errors import BipOptError

from .problem import Evaluation, TransitionProblem
from .steps import criterion, linearized_rows, onto_conditions, qp_step


def _check_points(problem, opt, values, grad, margins, margin_jac) -> tuple:
    """(points, error control per point, roles) of :func:`optimality_checks` at
    ``values``.  ``grad`` None: without the central differences' points (they are picked
    by the gradient), the others as they will be (:func:`check_spares`)."""
    z = problem.to_z(values)
    points, fine, roles = [], [], []
    if opt.central_differences:
        points.append(np.asarray(values, dtype=float))
        fine.append(False)
        roles.append(("base", None))
        h = 1e-3
        for i in (np.argsort(-np.abs(grad * problem.span))[:opt.central_differences] if grad is not None else ()):
            zp, zm = z.copy(), z.copy()
            zp[i] = min(z[i] + h, 1.0)
            zm[i] = max(z[i] - h, 0.0)
            points += [problem.from_z(zp), problem.from_z(zm)]
            fine += [False, False]
            roles += [("plus", (i, zp[i] - zm[i])), ("minus", None)]
    rng = np.random.default_rng(opt.seed)
    s = opt.perturbation_size
    for _ in range(opt.perturbations):
        dz = s * rng.choice([-1.0, 1.0], size=z.size)
        dz = np.where(z + dz > 1.0, -np.abs(dz), np.where(z + dz < 0.0, np.abs(dz), dz))  # stay feasible
        projected = False
        C, d = linearized_rows(margins, margin_jac, restore=False)
        if C is not None:  # the nearest that keeps the linearized posture conditions met
            if not np.all(C @ dz >= d):
                dz, projected = qp_step(np.eye(z.size), -dz, -z, 1.0 - z, C, d)[0], True
            dz = onto_conditions(problem, z + dz) - z  # on a curved condition, back onto it
        points.append(problem.from_z(z + dz))
        fine.append(True)
        roles.append(("perturbation", (dz, projected)))
    return points, fine, roles


def check_spares(problem, opt, values):
    """The points :func:`optimality_checks` would solve if ``values`` were the optimum, but
    those of the central differences: a ``spare`` of :meth:`TransitionProblem.evaluate`
    (their phases solved by the idle workers of the batch that evaluates ``values``)."""
    def points():
        try:
            _, margins, margin_jac = problem.margin_jacobian(values)
        except BipOptError:  # no posture there: that evaluation fails, no checks follow
            return []
        return list(zip(*_check_points(problem, opt, values, None, margins, margin_jac)[:2]))
    return points


def optimality_checks(problem: TransitionProblem, point: Evaluation, opt, say) -> dict:
    """Checks at the optimum ``point`` (error-controlled), all their evaluations solved in
    one batch (:meth:`TransitionProblem.evaluate_many`).

    * The costate gradient against a central difference of J*, on the fixed uniform
      meshes of ``solver.nodes`` per piece, or with ``solver.direct = "nlp"`` the NLP's
      intervals per piece at the optimum (J* smooth there; the error control's meshes
      change from one solve to the next), for the values with the largest |dJ*/dz| at
      the optimum (``opt.central_differences`` of them), step 1e-3 of the range; the
      costate gradient compared is the fixed meshes' own, at the optimum.
    * ``opt.perturbations`` random feasible perturbations of every free value by
      +-``opt.perturbation_size`` of its range (inwards at a bound; where one would
      break a linearized posture condition, the nearest that does not),
      error-controlled: none should lower J*.
    """
    t_start = time.perf_counter()
    out = {"mesh_nodes_per_piece": problem.nodes, "central_difference": [], "perturbations": []}
    points, fine, roles = _check_points(problem, opt, point.values, point.grad, point.margins, point.margin_jac)
    s = opt.perturbation_size
    if not points:
        return dict(out, min_delta_cost=None, lowered=0, seconds=0.0)
    say(f"optimize: checks at the optimum, {len(points)} evaluations in one batch")
    used = problem.spare["used"]
    evals = problem.evaluate_many(points, fine, mesh_at=point.values)  # the differences on the optimum's meshes
    out["phase_solves_done_earlier"] = problem.spare["used"] - used  # by idle workers (check_spares)
    base = None
    for k, ((role, data), e) in enumerate(zip(roles, evals)):
        if role == "base":
            base = e
            if e.success:
                out["fixed_mesh_cost"] = e.cost
                out["fixed_mesh_max_scaled_projected_gradient"] = criterion(problem, e)
            else:
                out["message"] = f"the optimum on the fixed meshes: {e.message}"
        elif role == "plus":
            (i, step), ep, em = data, e, evals[k + 1]
            p = problem.params[i]
            row = {"name": p.name}
            if base.success and ep.success and em.success:
                g = float(base.grad[i] * p.span)
                fd = (ep.cost - em.cost) / step
                # the mean of the gradients at the difference's two points: J*(z+) - J*(z-) is the
                # integral of dJ*/dz between them, so this is the check where J* bends faster than
                # the step resolves (a bound or a feasibility edge), to the trapezoid rule's error
                g_ends = float(0.5 * (ep.grad[i] + em.grad[i]) * p.span)
                row.update(costate_dJ_dz=g, central_difference_dJ_dz=float(fd), step_z=float(step),
                           relative_difference=float(abs(fd - g) / max(abs(fd), abs(g), 1e-300)),
                           costate_dJ_dz_at_the_two_points=[float(ep.grad[i] * p.span), float(em.grad[i] * p.span)],
                           relative_difference_to_their_mean=float(abs(fd - g_ends) / max(abs(fd), abs(g_ends), 1e-300)))
            else:
                row["message"] = next(x.message for x in (base, ep, em) if not x.success)[:300]
            out["central_difference"].append(row)
            say(f"optimize: check {p.name} (fixed meshes): dJ*/dz from the costates "
                f"{row.get('costate_dJ_dz', float('nan')):.6g}, central difference "
                f"{row.get('central_difference_dJ_dz', float('nan')):.6g}"
                + (f" (the costates' mean at its two points {0.5 * sum(row['costate_dJ_dz_at_the_two_points']):.6g})"
                   if "costate_dJ_dz_at_the_two_points" in row else ""))
        elif role == "perturbation":
            dz, projected = data
            row = {"dz": dz.tolist(), "projected_on_posture_conditions": projected, "success": bool(e.success)}
            if e.success:
                row["delta_cost"] = float(e.cost - point.cost)
            else:
                row["message"] = e.message[:300]
            out["perturbations"].append(row)
    d = [r["delta_cost"] for r in out["perturbations"] if r["success"]]
    out["min_delta_cost"] = float(min(d)) if d else None
    out["lowered"] = int(sum(x < 0 for x in d))
    out["seconds"] = time.perf_counter() - t_start
    if opt.perturbations:
        n = len(out["perturbations"])
        say(f"optimize: {len(d)} of {n} random perturbations of {s:g} of each range solved"
            + (f": J* rises by at least {out['min_delta_cost']:.4g}, lowered {out['lowered']} times" if d else ""))
    return out
