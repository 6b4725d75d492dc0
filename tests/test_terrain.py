"""Obstacles on the ground (bip_opt.terrain, ``[[obstacle]]``, docs/gait.md "Obstacles").

References:
* the zones' profiles against hand values (the bell (27); the box's flat top and C^1
  shoulders) and their slopes against central differences;
* the sole's clearance over a box against hand-placed soles (over it, cutting a corner
  between the sampled points, beside it);
* the configuration: ``[[obstacle]]`` read, written by ``--print-config``-style TOML and
  read back; bad obstacles refused by the command with exit 2 naming the key and the
  limit, before any solve;
* the report's clearance of a solved single support over a 0.10 m box, at the nodes and
  between them, against a dense check of its own (the convergence over obstacles, both
  speeds of the issue and the energies are benchmarks/bench_obstacles.py's).
"""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

from bip_opt.gait.config import load_config, to_toml
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.report import analyse
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.terrain import Zone

from conftest import assert_refused_before_any_solve

BOX = "[[obstacle]]\nx_m = [0.055, 0.155]\nheight_m = 0.10\nmargin_m = 0.01\n"


def test_profiles_against_hand_values_and_their_slopes():
    bell = Zone("bell", -0.2, 0.2, 0.04)
    x = np.array([-0.3, -0.2, -0.1, 0.0, 0.1, 0.25])
    u = x / 0.2
    np.testing.assert_allclose(bell.profile(x)[0], np.where(np.abs(u) < 1, 0.04 * (1 - u * u) ** 2, 0.0),
                               atol=1e-15)
    box = Zone("box", 0.1, 0.2, 0.1, 0.02)
    H = 0.12
    # R = [0.08, 0.22] x [0, 0.12]; shoulders over [0.06, 0.08] and [0.22, 0.24]
    hand = {0.05: 0.0, 0.06: 0.0, 0.07: H * (1 - 0.25) ** 2, 0.08: H, 0.15: H, 0.22: H,
            0.23: H * (1 - 0.25) ** 2, 0.24: 0.0, 0.3: 0.0}
    f, _ = box.profile(np.array(list(hand)))
    np.testing.assert_allclose(f, list(hand.values()), atol=1e-12)
    assert box.support == pytest.approx((0.06, 0.24)) and box.top == pytest.approx(H)
    for zone in (bell, box):  # slopes against central differences, away from the joins
        xs = np.linspace(zone.support[0] + 1e-3, zone.support[1] - 1e-3, 57)
        xs = xs[np.min(np.abs(xs[:, None] - np.array([0.08, 0.22])[None, :]), axis=1) > 1e-4]
        h = 1e-7
        fd = (zone.profile(xs + h)[0] - zone.profile(xs - h)[0]) / (2 * h)
        np.testing.assert_allclose(zone.profile(xs)[1], fd, rtol=1e-6, atol=1e-6)
        # continuity with the first derivative at the shoulders' ends (C^1)
        for x0 in (zone.support[0], zone.support[1]) + ((0.08, 0.22) if zone.shape == "box" else ()):
            lo, hi = zone.profile(np.array([x0 - 1e-9, x0 + 1e-9]))
            assert abs(lo[0] - lo[1]) < 1e-7 and abs(hi[0] - hi[1]) < 1e-5


def test_a_bells_margin_grows_its_zone_not_the_bell_it_keeps_clear():
    bell = Zone("bell", 0.1, 0.2, 0.1, corners=True)
    grown = Zone("bell", 0.1, 0.2, 0.1, 0.01, corners=True)
    # the zone: the bell on (0.09, 0.21), 0.11 high; above the bell itself everywhere on (0.1, 0.2)
    x = np.linspace(0.08, 0.22, 141)
    u = (2 * x - 0.3) / 0.12
    np.testing.assert_allclose(grown.profile(x)[0], np.where(np.abs(u) < 1, 0.11 * (1 - u * u) ** 2, 0.0), atol=1e-15)
    assert np.all(grown.profile(x)[0] >= bell.profile(x)[0])
    assert grown.support == pytest.approx((0.09, 0.21)) and grown.top == pytest.approx(0.11)
    np.testing.assert_allclose(grown.corner_points(), [(0.15, 0.11)], atol=1e-15)
    # the clearance is the bell's own: a flat sole 0.105 m up clears the bell (by 5-7 mm between
    # its sampled points), though it lies inside the zone, which is 0.11 m high
    sole = np.array([0.0, 0.105]), np.array([0.29, 0.105])
    assert grown.sole_clearance(*sole) == pytest.approx(bell.sole_clearance(*sole), abs=1e-15)
    assert 0.005 - 1e-12 <= grown.sole_clearance(*sole) < 0.0075


def test_sole_clearance_over_a_box():
    box = Zone("box", 0.1, 0.2, 0.1, 0.02)
    # a flat sole 0.15 m up, spanning the box: 0.05 m above it
    assert box.sole_clearance(np.array([0.0, 0.15]), np.array([0.29, 0.15])) == pytest.approx(0.05)
    # a sole from (0, 0) to (0.29, 0.29): over the box from X = 0.1 (Y = 0.1) on; the corner
    # (0.1, 0.1) lies on it, so the clearance is 0 (the nearest sampled point, X = 0.1015, alone
    # would give 1.5 mm)
    assert box.sole_clearance(np.array([0.0, 0.0]), np.array([0.29, 0.29])) == pytest.approx(0.0, abs=1e-12)
    # a sole cutting the corner between sampled points: the box's side is evaluated on its line
    heel, tip = np.array([0.0, 0.0]), np.array([0.29, 0.2])
    assert box.sole_clearance(heel, tip, samples=3) == pytest.approx(0.1 * 0.2 / 0.29 - 0.1)
    # a sole behind the box never lies over it
    assert box.sole_clearance(np.array([-0.3, 0.0]), np.array([-0.01, 0.0])) == math.inf


def test_obstacles_are_read_and_written_back(tmp_path):
    path = tmp_path / "box.toml"
    path.write_text(BOX + '\n[[obstacle]]\nshape = "bell"\nx_m = [0.06, 0.15]\nheight_m = 0.05\n')
    cfg = load_config(path)
    assert [(o.shape, o.x_m, o.height_m, o.margin_m, o.penalty_unit_mm) for o in cfg.obstacles] == [
        ("box", (0.055, 0.155), 0.10, 0.01, 0.2), ("bell", (0.06, 0.15), 0.05, 0.0, 0.2)]
    again = tmp_path / "again.toml"
    again.write_text(to_toml(cfg))
    assert load_config(again) == cfg
    assert "obstacle" not in load_config().to_dict()  # none: the summaries are as before
    example = load_config(Path(__file__).resolve().parents[1] / "examples" / "obstacle_box.toml")
    assert example.obstacles == load_config(tmp_path / "box.toml").obstacles[:1]  # the box of these tests


@pytest.mark.parametrize("text,key,needle", [
    ("[[obstacle]]\nx_m = [0.05, 0.15]\nheight_m = -0.1\n", "obstacle[0].height_m", "must be a finite number > 0"),
    ("[[obstacle]]\nx_m = [-0.05, 0.05]\nheight_m = 0.1\n", "obstacle[0].x_m", "overlaps the stance foot"),
    ("[[obstacle]]\nx_m = [0.1, 0.2]\nheight_m = 0.1\n", "obstacle[0].x_m", "overlaps the landing foot"),
    ("[[obstacle]]\nx_m = [0.08, 0.12]\nheight_m = 2.5\n", "obstacle[0].height_m", "the highest a sole point"),
    (BOX + "\n[[obstacle]]\nx_m = [0.08, 0.12]\nheight_m = 0.1\nmargin_m = 0.0\n", "obstacle[1].margin_m", "> 0"),
    ('[[obstacle]]\nshape = "bell"\nx_m = [0.08, 0.12]\nheight_m = 0.1\nmargin_m = -0.01\n', "obstacle[0].margin_m",
     "must be >= 0 (m) for a bell"),
    ('[[obstacle]]\nstep = "start"\nx_m = [0.08, 0.12]\nheight_m = 0.1\n', "obstacle[0].step", "'cyclic'"),
    ("[[obstacle]]\nx_m = [0.08, 0.12]\nheight_m = 0.1\nwidth_m = 0.1\n", "obstacle[0].width_m", "unknown key"),
    ("[[obstacle]]\nheight_m = 0.1\n", "obstacle[0].x_m", "is required"),
    ("[[obstacle]]\nx_m = [0.08, 0.12]\nheight_m = 0.1\npenalty_unit_mm = 0.0\n", "obstacle[0].penalty_unit_mm", "> 0"),
])
def test_bad_obstacles_exit_2_naming_the_key_before_any_solve(tmp_path, capsys, monkeypatch, text, key, needle):
    assert_refused_before_any_solve(capsys, tmp_path, text, key, needle, monkeypatch=monkeypatch)


def test_the_clearance_check_finds_a_cut_between_the_nodes(bip, tmp_path):
    """The cyclic single support at the shipped V = 0.75 m/s, L = 0.5 m over a 0.10 m high,
    0.10 m wide box mid-gap (and its copy one step back, which the rear foot lifts over),
    with the clearance curve's 1 mm penalty unit, solved on the fixed 41-node mesh (the smallest
    solve over an obstacle; it cuts the rear box between the nodes, measured).  The report's
    clearance, at the nodes and between them, against an independent dense check on the
    interpolant (64 samples per interval, every sole point of a 201-point sole); the
    phase is reported converged only if the solve is and the sole cuts no box, and its
    message names each box it cuts."""
    path = tmp_path / "box.toml"
    path.write_text(BOX + "penalty_unit_mm = 1.0\n")
    cfg = load_config(path)
    _, ssp = cyclic_step_specs(bip, cfg)
    assert [z.label for z in ssp.obstacles] == ["obstacle[0] (one step back)", "obstacle[0]"]
    res = solve_phase(bip, cfg, ssp, error_control=False)
    assert res.success, res.message  # the discrete equations on the fixed mesh (error_control=False)
    outcome = analyse(bip, cfg, res)
    entry = outcome.entry
    assert len(entry["obstacles"]) == 2
    a = outcome.arrays
    t = a["t"]
    spline = CubicHermiteSpline(t, a["theta"], a["theta_dot"])
    dense = np.linspace(0.0, 1.0, 65)[:-1]
    times = np.concatenate([(t[:-1, None] + dense[None, :] * np.diff(t)[:, None]).ravel(), t[-1:]])
    pos = [bip.frame_positions(th, ("A6", "B6")) for th in spline(times)]
    heel, tip = np.array([p["A6"] for p in pos]), np.array([p["B6"] for p in pos])
    for o, zone in zip(entry["obstacles"], ssp.obstacles):
        assert o["zone"]["label"] == zone.label
        ref = float(zone.sole_clearance(heel, tip, samples=201).min())
        # the report samples 8 points per interval: it can only be above the dense check, and
        # near it (the sole moves < 2 mm between samples here)
        assert ref - 1e-9 <= o["min_clearance_m"] <= ref + 2e-3, (o, ref)
        assert o["clear"] == (o["min_clearance_m"] >= 0)
        if not o["clear"]:
            assert zone.label in entry["message"] and "cuts" in entry["message"]
    assert entry["converged"] == (res.success and all(o["clear"] for o in entry["obstacles"]))
    # this solve cuts the rear box between the nodes (measured): the check's refusal is exercised
    assert not entry["converged"] and any(not o["clear"] for o in entry["obstacles"])


def test_the_direct_nlp_penalizes_the_zones_as_the_kernels_do(bip, rng):
    """The direct NLP's running cost (CasADi) against pmp.Piece's penalty terms for a single
    support with a box and a bell (corners kept, the box in its own unit) under the swing foot
    of the toe-off posture: equal at random postures near it, with the sole points' and the
    corners' penalties active at some of them."""
    from bip_opt.gait.nlp import PieceExpressions
    from bip_opt.gait.phase import piece_spec
    from bip_opt.planar import PlanarChain
    from bip_opt.pmp import Piece

    cfg = load_config()
    L = cfg.gait.step_length_m
    zones = (Zone("box", -L - 0.2, -L - 0.12, 0.1, 0.02, corners=True, unit=2e-4),
             Zone("bell", -L - 0.1, -L + 0.05, 0.08, corners=True))
    piece = Piece(bip, PlanarChain(bip), piece_spec(bip, cfg, "ssp", curve=(-L, L - 0.29), obstacles=zones))
    _, ssp = cyclic_step_specs(bip, cfg)
    r_S = cfg.solver.paper_level
    ex = PieceExpressions(piece, r_S)
    K = 24
    q = ssp.start.phase_q("ssp") + 0.05 * rng.standard_normal((K, piece.n))
    v, a = rng.standard_normal((K, piece.n)), rng.standard_normal((K, piece.n))
    u = 60.0 * rng.standard_normal((K, piece.nu))
    terms = piece.penalty_terms(piece.kinematics(q), r_S, 0.0)
    pen = sum(0.5 * f * (vv * vv).sum(axis=1) for f, vv, _ in terms)
    want = 0.5 * (u * u * piece.D).sum(axis=1) + pen
    got = np.array(ex.running_cost.map(K)(q.T, v.T, a.T, u.T)).ravel()
    assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()
    points, corners = terms[-2][1], terms[-1][1]
    assert np.count_nonzero(np.any(points != 0, axis=1)) >= 3 and np.count_nonzero(np.any(corners != 0, axis=1)) >= 3


def test_the_viewer_draws_each_obstacle_once(tmp_path):
    """The Meshcat blocks of a walk's obstacles: the cyclic single support (origin L) lists the
    box ahead of it, the stopping step (origin 2 L) the same box behind it: one block; a bell
    is drawn as slices under its curve."""
    from bip_opt.viz.meshcat_view import BELL_SLICES, _obstacle_blocks
    from bip_opt.viz.results import Results

    box = Zone("box", 0.055, 0.155, 0.1, 0.01, corners=True, label="obstacle[0]")
    bell = Zone("bell", 0.06, 0.15, 0.05, corners=True, label="obstacle[1]")
    phases = [{"name": "cyclic_ssp", "origin_x": 0.5}, {"name": "stop_ssp", "origin_x": 1.0}]
    summary = {"phases": [
        {"name": "cyclic_ssp", "obstacles": [{"zone": box.to_dict()}, {"zone": bell.to_dict()}]},
        {"name": "stop_ssp", "obstacles": [{"zone": box.shifted(-0.5).to_dict()}]}]}
    blocks = _obstacle_blocks(Results(tmp_path, summary, phases))
    assert blocks[0] == pytest.approx((0.555, 0.655, 0.1, 0.0)) and len(blocks) == 1 + BELL_SLICES
    for x0, x1, h, _ in blocks[1:]:
        assert 0.56 - 1e-12 <= x0 < x1 <= 0.65 + 1e-12
        assert 0 < h <= bell.profile(np.array([0.5 * (x0 + x1) - 0.5]))[0] + 1e-12
