"""Stairs (``[stair]``, ``bip-opt step stair``, docs/gait.md "Stairs").

References:
* the stair's zones against hand values: the ledge's two levels joined by a C^1 shoulder
  on the low side, the clearance bell on its ramp between the ground's levels; their
  slopes against central differences and the NLP's CasADi profiles against them;
* the sole's clearance of a stair's edge against hand-placed soles;
* the closure at a height: pmp's closed form and ``constraints.Closure`` (Pinocchio)
  against each other, and the heel-touch posture against Pinocchio's frames: the front
  heel on the stair, the front foot at rest, the stance foot where it was;
* "auto" hip shifts: the nearest shift with postures on both sides of it, one step
  nearer the level table's height has none;
* bad stairs refused with exit 2 naming the key and the limit, before any solve;
* a solved stair double support: the front heel held at the stair's height (the
  convergence of whole stair steps, up and down, and their energies are
  benchmarks/bench_stairs.py's).
"""

import numpy as np
import pytest

from bip_opt.constraints import Closure
from bip_opt.errors import ConfigError
from bip_opt.gait import transitions as tr
from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import stair_step_specs
from bip_opt.terrain import Zone, ground_height

from conftest import assert_refused_before_any_solve


def _central(zone, xs, h=1e-7):
    return (zone.profile(xs + h)[0] - zone.profile(xs - h)[0]) / (2 * h)


def test_the_ledge_and_the_ramp_against_hand_values_and_their_slopes():
    up = Zone("ledge", 0.1, 0.1, 0.0, 0.02, corners=True, y0=0.0, y1=0.05)
    down = Zone("ledge", 0.1, 0.1, 0.0, 0.02, corners=True, y0=0.0, y1=-0.05)
    # up: 0 left of the shoulder [0.08, 0.1], 0.05 from the edge on; u = (0.1 - X) / 0.02
    hand = {0.0: 0.0, 0.08: 0.0, 0.09: 0.05 * (1 - 0.25) ** 2, 0.1: 0.05, 0.3: 0.05}
    np.testing.assert_allclose(up.profile(np.array(list(hand)))[0], list(hand.values()), atol=1e-15)
    # down: 0 up to the edge, the shoulder [0.1, 0.12] down to -0.05
    hand = {0.0: 0.0, 0.1: 0.0, 0.11: -0.05 + 0.05 * (1 - 0.25) ** 2, 0.12: -0.05, 0.3: -0.05}
    np.testing.assert_allclose(down.profile(np.array(list(hand)))[0], list(hand.values()), atol=1e-15)
    assert up.support == pytest.approx((0.08, 0.1)) and down.support == pytest.approx((0.1, 0.12))
    np.testing.assert_allclose(up.corner_points(), [(0.1, 0.07)], atol=1e-15)
    np.testing.assert_allclose(down.corner_points(), [(0.1, 0.02)], atol=1e-15)
    # the bell of height 0.04 on (-0.5, 0.2) riding on the ramp from 0 to 0.05: hand values
    ramp = Zone("bell", -0.5, 0.2, 0.04, y0=0.0, y1=0.05)
    x = np.array([-0.6, -0.5, -0.15, 0.0, 0.2, 0.4])
    s = np.clip((x + 0.5) / 0.7, 0, 1)
    u = (2 * x + 0.3) / 0.7
    want = 0.05 * (3 * s * s - 2 * s ** 3) + np.where(np.abs(u) < 1, 0.04 * (1 - u * u) ** 2, 0.0)
    np.testing.assert_allclose(ramp.profile(x)[0], want, atol=1e-15)
    for zone, joins in ((up, (0.08, 0.1)), (down, (0.1, 0.12)), (ramp, (-0.5, 0.2))):
        xs = np.linspace(-0.7, 0.5, 241)
        xs = xs[np.min(np.abs(xs[:, None] - np.array(joins)[None, :]), axis=1) > 1e-4]
        np.testing.assert_allclose(zone.profile(xs)[1], _central(zone, xs), rtol=1e-6, atol=1e-6)
        for x0 in joins:  # C^1 at the joins
            f, df = zone.profile(np.array([x0 - 1e-9, x0 + 1e-9]))
            assert abs(f[0] - f[1]) < 1e-9 and abs(df[0] - df[1]) < 1e-5
        # the direct NLP's CasADi profile is the same function
        import casadi as ca

        X = ca.SX.sym("X")
        F = ca.Function("f", [X], [zone.profile_casadi(ca, X)])
        np.testing.assert_allclose(np.array(F(xs[None, :])).ravel(), zone.profile(xs)[0], atol=1e-15)


def test_the_edge_clearance_of_hand_placed_soles():
    up = Zone("ledge", 0.1, 0.1, 0.0, 0.02, corners=True, y0=0.0, y1=0.05)
    # a flat sole 0.08 m up spanning the edge: 0.03 m above the stair
    assert up.sole_clearance(np.array([0.0, 0.08]), np.array([0.29, 0.08])) == pytest.approx(0.03)
    # a sole from (0, 0) rising to (0.29, 0.0725): the edge lies 2.5 mm above it, between samples
    heel, tip = np.array([0.0, 0.0]), np.array([0.29, 0.0725])
    assert up.sole_clearance(heel, tip, samples=3) == pytest.approx(0.0725 * 0.1 / 0.29 - 0.05)
    # standing on the tread far from the edge: the tread is ground there, not the edge's
    assert up.sole_clearance(np.array([0.2, 0.05]), np.array([0.49, 0.05])) == np.inf
    # the toe 1 mm into the tread within the margin of the edge: cut
    assert up.sole_clearance(np.array([-0.2, 0.1]), np.array([0.11, 0.049])) == pytest.approx(-1e-3)
    assert ground_height((up,), 0.05) == 0.0 and ground_height((up,), 0.15) == 0.05


@pytest.mark.parametrize("rise", [0.07, -0.07])
def test_the_stair_postures_against_pinocchio(bip, rise):
    cfg = load_config(overrides={"stair": {"rise_m": rise}})
    L, ell = cfg.gait.step_length_m, bip.foot.sole_length
    x_t, x_i = tr.stair_states(bip, cfg)
    at = bip.frame_positions(x_t.theta, ("A1", "B1", "A6", "B6"))
    np.testing.assert_allclose(at["B1"], [0.0, 0.0], atol=1e-12)  # the stance foot flat at the origin
    np.testing.assert_allclose(at["A1"], [-ell, 0.0], atol=1e-12)
    np.testing.assert_allclose(at["A6"], [L - ell, rise], atol=1e-12)  # the heel on the stair
    for frame in ("A6", "B6"):  # the front foot at rest (impactless heel-touch)
        np.testing.assert_allclose(tr.point_velocity(bip, x_t, frame), 0.0, atol=1e-12)
    np.testing.assert_allclose(bip.frame_positions(x_i.theta, ("B6",))["B6"], [-L, -rise], atol=1e-12)
    dy_t, dy_i = tr.stair_hip_shifts(bip, cfg)
    hip = bip.frame_positions(x_t.theta, ("hip",))["hip"]
    assert hip[1] == pytest.approx(cfg.heel_touch.hip_y_m + dy_t, abs=1e-12)
    # the closure at the stair's height: pmp's closed form and Pinocchio's, zero at the posture
    specs = stair_step_specs(bip, cfg)
    dsp = specs[1]
    assert dsp.heel_y == rise and specs[2].origin_y == rise and specs[2].levels == (-rise, 0.0)
    from bip_opt.gait.phase.spec import make_pieces

    pieces, _ = make_pieces(bip, cfg, dsp)
    q = x_t.phase_q("dsp")
    for piece in pieces:
        C, Phi = piece.closure(q[None, :] + 0.03 * np.sin(np.arange(7))[None, :])
        cl = Closure(bip, dsp.heel_x, piece.nh, dsp.heel_y)
        cd = cl.create_data()
        np.testing.assert_allclose(C[0], cl.calc(cd, q + 0.03 * np.sin(np.arange(7))), atol=1e-12)
        np.testing.assert_allclose(Phi[0], cd.Phi, atol=1e-12)
        assert np.abs(piece.closure(q[None, :])[0][0, :2]).max() < 1e-12


@pytest.mark.parametrize("rise", [0.1, -0.1])
def test_auto_hip_shifts_are_the_nearest_to_half_the_rise_with_postures_to_spare(bip, rise):
    cfg = load_config(overrides={"stair": {"rise_m": rise}})
    step, r = tr.STAIR_SHIFT_STEP_M, tr.STAIR_SHIFT_RESERVE_M
    shifts = tr.stair_hip_shifts(bip, cfg)
    for which, dy, target in zip(("heel_touch", "toe_off"), shifts, (0.5 * rise, -0.5 * rise)):
        for d in (dy - r, dy, dy + r):
            tr._stair_posture(bip, cfg, which, d)  # a posture, no ConfigError
        if abs(dy - target) > 1e-12:  # one step nearer half the rise, a posture is missing within the reserve
            nearer = dy + np.sign(target - dy) * step
            with pytest.raises(ConfigError):
                for d in (nearer - r, nearer, nearer + r):
                    tr._stair_posture(bip, cfg, which, d)
    # measured at the shipped gait: up, neither shift reaches half the rise (the rear leg at the
    # toe-off on the stair is nearly stretched, the stance leg at the heel-touch); down, the hip
    # sinks beyond half the drop at the heel-touch (the front leg is nearly stretched) and stays
    # below half the rise at the toe-off
    if rise > 0:
        assert shifts[0] < 0.5 * rise and shifts[1] > -0.5 * rise
    else:
        assert shifts[0] < 0.5 * rise and shifts[1] < -0.5 * rise


@pytest.mark.parametrize("text,key,needle", [
    ("[stair]\nrise_m = 0.3\n", "stair.rise_m", "a step up can be at most 0.102 m high at this gait"),
    ("[stair]\nrise_m = 0.1023\n", "stair.rise_m", "a step up can be at most 0.102 m high at this gait"),
    ("[stair]\nrise_m = -0.6\n", "stair.rise_m", "a step down can be at most"),
    ("[stair]\nrise_m = 0.05\nedge_fraction = 0.05\n", "stair.edge_fraction", "edge_fraction in (0.0952, 0.9048)"),
    ("[stair]\nrise_m = 0.05\nedge_fraction = 1.0\n", "stair.edge_fraction", "must lie in (0, 1)"),
    ("[stair]\nrise_m = 0.05\nmargin_m = 0.15\n", "stair.margin_m", "the margin must be below 0.1050 m"),
    ("[stair]\nrise_m = 0.05\nmargin_m = 0.0\n", "stair.margin_m", "must be > 0"),
    ("[stair]\nrise_m = 0.05\ntoe_off_hip_dy_m = 0.4\n", "stair.toe_off_hip_dy_m", "[-0.25, 0.25]"),
    ("[stair]\nrise_m = 0.1\ntoe_off_hip_dy_m = 0.05\n", "stair.toe_off_hip_dy_m", "the stair's toe_off"),
])
def test_bad_stairs_exit_2_naming_the_key_before_any_solve(tmp_path, capsys, monkeypatch, text, key, needle):
    assert_refused_before_any_solve(capsys, tmp_path, text, key, needle, step=("stair",), monkeypatch=monkeypatch)


def test_a_stair_double_support_holds_the_heel_on_the_stair(bip):
    """The double support after a 0.05 m step up on the fixed mesh (exact closure): the
    front heel stays at the stair's height and the foot lands flat on it."""
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.report import analyse

    cfg = load_config()
    dsp = stair_step_specs(bip, cfg)[1]
    res = solve_phase(bip, cfg, dsp, error_control=False)
    assert res.success, res.message
    a = analyse(bip, cfg, res).arrays
    # held at acceleration level, the closure drifts by the scheme's error between the nodes
    # (1.4e-7 m at most here, measured): 1 um, against the 0.05 m it would be off on level ground
    heel = np.array([bip.frame_positions(th, ("A6",))["A6"] for th in a["theta"]])
    np.testing.assert_allclose(heel, np.broadcast_to([dsp.heel_x, cfg.stair.rise_m], heel.shape), atol=1e-6)
    tip = bip.frame_positions(a["theta"][-1], ("B6",))["B6"]
    np.testing.assert_allclose(tip, [cfg.gait.step_length_m, cfg.stair.rise_m], atol=1e-6)


# --- walks of several steps (bip-opt walk --steps N, [[step]]) ------------------------------
def _continuous(bip, specs):
    """Each phase starts when the one before it ends, with both feet where that one left
    them in the world (each frame's origin at its stance or rear tip, ``origin_x``,
    ``origin_y``; the legs exchanged at each toe-off) and the same rates."""
    from bip_opt.gait.transitions import legs_swapped, swap_legs

    def world(spec, state):
        pos = bip.frame_positions(state.theta, ("A1", "B1", "A6", "B6"))
        return {k: v + np.array([spec.origin_x, spec.origin_y]) for k, v in pos.items()}

    for a, b in zip(specs, specs[1:]):
        assert b.t0 == pytest.approx(a.t0 + a.duration, abs=1e-12), (a.name, b.name)
        before, after = world(a, a.end), world(b, b.start)
        pairs = (("A1", "A6"), ("B1", "B6"), ("A6", "A1"), ("B6", "B1")) if legs_swapped(a.kind, b.kind) else (
            ("A1", "A1"), ("B1", "B1"), ("A6", "A6"), ("B6", "B6"))
        for p, q in pairs:
            np.testing.assert_allclose(before[p], after[q], atol=1e-12, err_msg=f"{a.name} -> {b.name}: {p}")
        end = swap_legs(bip, a.end) if legs_swapped(a.kind, b.kind) else a.end
        np.testing.assert_allclose(end.theta_dot, b.start.theta_dot, atol=1e-12, err_msg=f"{a.name} -> {b.name}")


def test_a_walk_of_one_step_is_the_walk_and_more_steps_join_continuously(bip, tmp_path):
    from bip_opt.gait.sequence import walk_specs

    cfg = load_config()
    one = walk_specs(bip, cfg)
    assert [s.name for s in one] == ["start_ssp", "cyclic_dsp", "cyclic_ssp", "decel_dsp", "stop_ssp"]
    assert [s.name for s in walk_specs(bip, cfg, steps=1)] == [s.name for s in one]
    three = walk_specs(bip, cfg, steps=3)
    assert [s.name for s in three] == ["start_ssp"] + [f"step{n}_{k}" for n in (1, 2, 3) for k in ("dsp", "ssp")] + [
        "decel_dsp", "stop_ssp"]
    for s in three[1:7]:  # every level step is the cyclic step, one step length on
        ref = one[1] if s.kind == "dsp" else one[2]
        np.testing.assert_array_equal(s.start.theta, ref.start.theta)
        np.testing.assert_array_equal(s.end.theta, ref.end.theta)
        assert s.duration == ref.duration
    _continuous(bip, three)
    assert three[-1].origin_x == pytest.approx(4 * cfg.gait.step_length_m)
    # a stair at the first step, then two level steps on it
    path = tmp_path / "stair.toml"
    path.write_text("[[step]]\nrise_m = 0.05\n\n[[step]]\n\n[[step]]\n")
    stair = walk_specs(bip, load_config(path))
    _continuous(bip, stair)
    by = {s.name: s for s in stair}
    assert by["step1_ssp"].levels == (0.0, 0.05) and by["step2_dsp"].heel_y == 0.05
    assert by["step2_ssp"].levels == (-0.05, 0.0) and by["step2_ssp"].origin_y == 0.05
    assert [z.shape for z in by["step1_ssp"].obstacles] == ["ledge"] and by["step3_ssp"].obstacles == ()
    assert by["stop_ssp"].origin_y == 0.05 and by["decel_dsp"].heel_y == 0.0


def test_a_walk_places_each_steps_obstacle_in_its_own_gap(bip, tmp_path):
    from bip_opt.gait.sequence import walk_specs

    path = tmp_path / "walk.toml"
    path.write_text("[[step]]\n\n[[step]]\nrise_m = 0.05\n\n[[step]]\n\n[[step]]\n\n"
                    "[[obstacle]]\nstep = 0\nx_m = [0.055, 0.155]\nheight_m = 0.05\n")
    specs = {s.name: s for s in walk_specs(bip, load_config(path))}
    L = 0.5
    assert [(z.label, z.a) for z in specs["step1_ssp"].obstacles] == [("obstacle[0]", 0.055)]
    # the next single support passes it behind, then lands on the stair over its edge
    assert [(z.shape, z.label) for z in specs["step2_ssp"].obstacles] == [("ledge", "stair edge"),
                                                                            ("box", "obstacle[0] (one step back)")]
    assert specs["step2_ssp"].obstacles[1].a == pytest.approx(0.055 - L)
    assert all(z.shape == "ledge" for z in specs["step3_ssp"].obstacles) and not specs["start_ssp"].obstacles


@pytest.mark.parametrize("text,args,key,needle", [
    ("[[step]]\nrise_m = 0.05\n", (), "step[0].rise_m", "must be 0 at the last step"),
    ("[[step]]\nrise_m = 0.05\n[[step]]\nrise_m = 0.05\n[[step]]\n", (), "step[1].rise_m", "two edges"),
    ("[[step]]\nrise_m = 0.05\n[[step]]\n[[obstacle]]\nx_m = [0.08, 0.12]\nheight_m = 0.05\n", (), "step[0].rise_m",
     '"cyclic" obstacles'),
    ("[[step]]\n[[obstacle]]\nstep = 3\nx_m = [0.08, 0.12]\nheight_m = 0.05\n", (), "obstacle[0].step",
     "the walk has 1 steps"),
    ("[[step]]\nrise_m = 0.05\n[[step]]\n[[obstacle]]\nstep = 0\nx_m = [0.08, 0.12]\nheight_m = 0.05\n", (),
     "obstacle[0].step", "rises by 0.05 m"),
    ("[[step]]\nrise_m = 0.3\n[[step]]\n", (), "step[0].rise_m", "a step up can be at most"),
    ("[[step]]\nrise_m = 0.05\nedge_fraction = 0.01\n[[step]]\n", (), "step[0].edge_fraction", "edge_fraction in"),
    ("[[step]]\nheight_m = 0.05\n", (), "step[0].height_m", "unknown key"),
    ("[[step]]\n[[step]]\n", ("--steps", "1"), "--steps", "at least as many steps"),
    ("", ("--steps", "2", "--optimize-transitions"), "--optimize-transitions", "one cyclic step only"),
])
def test_bad_walks_exit_2_naming_the_key_before_any_solve(tmp_path, capsys, monkeypatch, text, args, key, needle):
    assert_refused_before_any_solve(capsys, tmp_path, text, key, needle, command="walk", args=args,
                                    monkeypatch=monkeypatch)


def test_an_obstacle_of_a_walks_step_is_refused_by_the_cyclic_step(tmp_path, capsys):
    assert_refused_before_any_solve(capsys, tmp_path, "[[obstacle]]\nstep = 1\nx_m = [0.08, 0.12]\nheight_m = 0.05\n",
                                    "obstacle[0].step", "belongs to a walk of several steps")


def test_the_simulation_refuses_a_walk_that_leaves_level_ground():
    from bip_opt.errors import BipOptError
    from bip_opt.sim.run import simulate_results

    phases = [{"name": "step1_ssp", "origin_y": 0.0}, {"name": "step2_ssp", "origin_y": 0.05}]
    with pytest.raises(BipOptError, match="step2_ssp stand on a stair"):
        simulate_results(None, phases)
