"""Walking on a slope (``gait.slope_deg``, docs/gait.md "Slopes"): every kernel works in the
ground's frame, where the slope turns gravity.

References:
* the closed-form planar model (potential, its gradient and Hessian) against Pinocchio's
  generalized gravity and centre of mass with the turned gravity vector;
* the maximum-principle pieces (state equation, reactions, adjoint) and the NLP's CasADi
  expressions against Pinocchio's kernels, reused from test_pmp and test_nlp on the
  sloped model;
* statics by hand: a robot at rest on one flat foot on the slope is held by a ground force
  m g (sin a, cos a), its centre of pressure where the vertical through the centre of
  mass meets the ground;
* a solved cyclic step: the joints' net work over the cycle is the potential energy the
  robot gains, m g L sin a (0 on level ground), an energy balance no kernel states;
* the configuration's refusals, before any solve.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from bip_opt import cli
from bip_opt.errors import ConfigError
from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.io import read_results
from bip_opt.model import BipModel
from bip_opt.planar import PlanarChain
from conftest import assert_refused_before_any_solve
from helpers import make_dynamics, standing_theta
import test_nlp
import test_pmp

SLOPE_DEG = 7.0  # the model's checks: any inclination
GAIT_SLOPE_DEG = -5.0  # a gait the shipped postures walk (docs/gait.md, "Slopes")


@pytest.fixture(scope="module")
def sloped():
    return BipModel(slope_rad=math.radians(SLOPE_DEG))


@pytest.fixture(scope="module")
def sloped_chain(sloped):
    return PlanarChain(sloped)


def test_the_gravity_vector_is_turned_by_the_slope(sloped, sloped_chain):
    a, g = math.radians(SLOPE_DEG), 9.81
    np.testing.assert_allclose(sloped.gravity_vector, [-g * math.sin(a), -g * math.cos(a)], rtol=1e-15)
    assert sloped.gravity == pytest.approx(g, rel=1e-15)
    np.testing.assert_allclose(sloped_chain.weight, -sloped.total_mass * sloped.gravity_vector, rtol=1e-15)
    level = BipModel()
    assert list(level.gravity_vector) == [0.0, -9.81] and level.slope_rad == 0.0


def test_the_planar_potential_is_pinocchios_on_a_slope(sloped, sloped_chain, rng):
    """V = -m g.G against Pinocchio's centre of mass and its turned gravity; dV/dtheta against
    its generalized gravity; the Hessian's diagonal against central differences of dV."""
    ch, full, ph = sloped_chain, sloped.full, sloped.dsp
    data = full.createData()
    g3 = full.gravity.linear
    for _ in range(10):
        theta = rng.uniform(-np.pi, np.pi, 7)
        phi = ph.phi_from_theta(theta)
        c, s = ch.trig(theta)
        com = pin.centerOfMass(full, data, phi)
        assert ch.potential(c, s) == pytest.approx(-sloped.total_mass * float(g3 @ com), rel=1e-12, abs=1e-9)
        G_pin = ph.S_inv.T @ pin.computeGeneralizedGravity(full, data, phi)
        dV, d2V = ch.potential_gradient(c, s)
        np.testing.assert_allclose(dV, G_pin, rtol=0, atol=1e-10)
        h = 1e-6
        for k in range(7):
            e = np.zeros(7)
            e[k] = h
            diff = (ch.potential_gradient(*ch.trig(theta + e))[0][k] - ch.potential_gradient(*ch.trig(theta - e))[0][k])
            assert d2V[k] == pytest.approx(diff / (2 * h), abs=1e-6)
    # the slope moves the gradient: a level model's differs
    level = PlanarChain(BipModel())
    assert np.abs(level.potential_gradient(c, s)[0] - dV).max() > 1.0


@pytest.mark.parametrize("kind,nh", test_pmp.KINDS)
def test_state_equation_reactions_and_adjoint_on_a_slope(sloped, sloped_chain, rng, kind, nh):
    """The pieces' closed forms against Pinocchio's dynamics and reaction map (both with the
    turned gravity), and the adjoint against Pinocchio's Lagrangian: test_pmp's checks on
    the sloped model."""
    cfg = load_config(overrides={"gait": {"slope_deg": SLOPE_DEG}, "limits": {"torque_Nm": 1000.0}})  # node states only
    test_pmp.test_state_equation_and_reactions_match_pinocchio(sloped, sloped_chain, cfg, rng, kind, nh)
    test_pmp.test_adjoint_is_minus_dL_dx(sloped, sloped_chain, cfg, rng, kind, nh, False)


def test_the_nlps_expressions_are_the_kernels_on_a_slope(rng):
    """The direct stage's CasADi dynamics and reactions against pmp.Piece on the sloped
    model (test_nlp's checks), single and double support."""
    from bip_opt.gait.phase import make_pieces

    bip = BipModel(slope_rad=math.radians(GAIT_SLOPE_DEG))
    cfg = load_config(overrides={"gait": {"slope_deg": GAIT_SLOPE_DEG}})
    specs = cyclic_step_specs(bip, cfg)
    test_nlp.test_the_expressions_are_the_kernels_of_the_indirect_stage(
        (cfg, specs[1], make_pieces(bip, cfg, specs[1])[0][0]), rng)
    pieces, breaks = make_pieces(bip, cfg, specs[0])
    test_nlp.test_the_double_support_expressions_are_the_kernels((cfg, specs[0], pieces, breaks), rng)


def test_standing_on_one_foot_on_a_slope_by_hand(sloped):
    """At rest on the flat stance foot, the torques that hold the posture leave the ground a
    force m g (sin a, cos a) in the slope's frame (friction holds the robot up the slope),
    its centre of pressure where the vertical through the centre of mass meets the ground,
    X_G - Y_G tan a."""
    from bip_opt.constraints import ReactionMap

    a = math.radians(SLOPE_DEG)
    dyn = make_dynamics(sloped, "ssp")
    d = dyn.create_data()
    th = standing_theta(sloped)
    th[1] -= 0.12  # lean forward, into the slope
    x = np.concatenate([th[1:], np.zeros(6)])
    tau = np.linalg.solve(sloped.ssp.B, dyn.gravity(d, x[:6]))
    np.testing.assert_allclose(dyn.calc(d, x, tau)[6:], 0.0, atol=1e-9)
    rm = ReactionMap(dyn)
    r0, R = rm.calc(rm.create_data(), d, x)
    T, N_A1, N_B1 = r0 + R @ tau
    mg = sloped.total_mass * 9.81
    assert T == pytest.approx(mg * math.sin(a), rel=1e-12)
    assert N_A1 + N_B1 == pytest.approx(mg * math.cos(a), rel=1e-12)
    com = pin.centerOfMass(sloped.full, sloped.full.createData(), sloped.dsp.phi_from_theta(th))
    x_cop = -sloped.foot.sole_length * N_A1 / (N_A1 + N_B1)
    assert x_cop == pytest.approx(com[0] - com[2] * math.tan(a), abs=1e-12)


def test_the_cyclic_step_on_a_slope_pays_for_the_climb(tmp_path):
    """A cyclic step 5 degrees downhill (short mesh, coarse defect, the NLP start), solved: converged, and the
    joints' net work over the cycle, the integral of tau . phi_dot, is the potential energy
    gained, m g L sin a (-44.8 J here); on level ground it would be about 0. The trunk is
    upright in the world: 5 degrees back in the slope's frame."""
    cfg_path = tmp_path / "slope.toml"
    cfg_path.write_text(f"[gait]\nslope_deg = {GAIT_SLOPE_DEG}\n[solver]\nnodes = 21\ntol = 1.0e-2\ndirect = \"nlp\"\n")
    out = tmp_path / "step"
    assert cli.main(["step", "cyclic", "--config", str(cfg_path), "--out", str(out), "--quiet", "--jobs", "1"]) == 0
    summary, phases = read_results(out)
    assert all(p["converged"] for p in summary["phases"])
    assert summary["config"]["gait"]["slope_deg"] == GAIT_SLOPE_DEG
    work = sum(np.trapezoid(np.sum(p["tau"] * p["joint_rates"], axis=1), p["t"]) for p in phases)
    cfg = load_config(cfg_path)
    climb = BipModel().total_mass * 9.81 * cfg.gait.step_length_m * math.sin(math.radians(GAIT_SLOPE_DEG))
    assert work == pytest.approx(climb, abs=1.0), (work, climb)
    # trunk angle: upright in the world, so theta_7 = 90 deg - slope in the ground's frame
    ssp = next(p for p in phases if p["kind"] == "ssp")
    assert math.degrees(ssp["theta"][0, 6]) == pytest.approx(90.0 - GAIT_SLOPE_DEG, abs=1e-9)


@pytest.mark.parametrize("text,needles", [
    ("[gait]\nslope_deg = 30.0\n", ["gait.slope_deg", "30.0", "26.57", "friction_coefficient"]),
    ("[gait]\nslope_deg = -12.0\nfriction_coefficient = 0.2\n", ["gait.slope_deg", "-12.0", "11.31"]),
    ("[gait]\nslope_deg = 3.0\n[[obstacle]]\nx_m = [0.055, 0.155]\nheight_m = 0.05\nmargin_m = 0.01\n",
     ["gait.slope_deg", "3.0", "[[obstacle]]"]),
    ("[gait]\nslope_deg = 3.0\n[[step]]\nrise_m = 0.05\n[[step]]\n", ["gait.slope_deg", "stairs"]),
])
def test_bad_slopes_are_refused_naming_key_value_and_limit(tmp_path, text, needles):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    for n in needles:
        assert n in str(e.value), (n, str(e.value))


def test_a_stair_on_a_slope_is_refused_before_any_solve(tmp_path, capsys, monkeypatch):
    assert_refused_before_any_solve(capsys, tmp_path, "[gait]\nslope_deg = 2.0\n", "gait.slope_deg", "stair",
                                    step=("stair",), monkeypatch=monkeypatch)


def test_the_physics_engine_turns_gravity_as_the_kernels_do():
    from bip_opt.sim.model import SimSettings, mjcf_xml

    cfg = load_config(overrides={"gait": {"slope_deg": SLOPE_DEG}})
    bip = BipModel(slope_rad=cfg.gait.slope_rad)
    xml = mjcf_xml(bip, SimSettings.from_config(cfg))
    gx, gy = (float(v) for v in bip.gravity_vector)
    assert f'gravity="{gx!r} 0 {gy!r}"' in xml
    assert 'gravity="0 0 -9.81"' in mjcf_xml(BipModel(), SimSettings.from_config(load_config()))


def test_the_momentum_bounds_on_a_slope_by_hand():
    """check_contact_momentum on a slope: the ground's normal impulse over a phase is
    m (g cos(a) T + dv_y) and its tangential impulse m (dv_x + g sin(a) T) (the momentum
    balance in the ground's frame, written here with g and a, not the model's vector): at
    each bound the check passes, just beyond it it refuses, naming the key."""
    from bip_opt.gait.transitions import check_contact_momentum, com_velocity, loaded_point_seconds

    a = math.radians(GAIT_SLOPE_DEG)
    bip = BipModel(slope_rad=a)
    cfg = load_config(overrides={"gait": {"slope_deg": GAIT_SLOPE_DEG}})
    specs = cyclic_step_specs(bip, cfg)
    m, g = bip.total_mass, 9.81
    normal, tangential, seconds = [], [], []
    for s in specs:
        dv = com_velocity(bip, s.end) - com_velocity(bip, s.start)
        normal.append(m * (g * math.cos(a) * s.duration + dv[1]))
        tangential.append(m * (dv[0] + g * math.sin(a) * s.duration))
        seconds.append(loaded_point_seconds(s)[0])
    nmin = min(N / sec for N, sec in zip(normal, seconds))
    fmin = max(abs(T) / N for T, N in zip(tangential, normal))
    assert abs(tangential[1]) > 0.5 * m * g * abs(math.sin(a)) * specs[1].duration  # gravity's share counts

    def with_(key, value):
        return load_config(overrides={"gait": {"slope_deg": GAIT_SLOPE_DEG, key: value}})

    check_contact_momentum(bip, with_("min_normal_force_N", 1.0009 * nmin), specs)
    with pytest.raises(ConfigError, match="normal momentum") as e:
        check_contact_momentum(bip, with_("min_normal_force_N", 1.0011 * nmin), specs)
    assert e.value.key == "gait.min_normal_force_N"
    check_contact_momentum(bip, with_("friction_coefficient", 1.0011 * fmin), specs)
    with pytest.raises(ConfigError, match="along the slope") as e:
        check_contact_momentum(bip, with_("friction_coefficient", 0.9989 * fmin), specs)
    assert e.value.key == "gait.friction_coefficient"


def test_a_model_of_another_slope_than_the_configuration_is_refused():
    from bip_opt.errors import ArgumentError

    with pytest.raises(ArgumentError, match="slope"):
        cyclic_step_specs(BipModel(), load_config(overrides={"gait": {"slope_deg": GAIT_SLOPE_DEG}}))


def test_the_export_header_says_the_frame_of_a_slope():
    from bip_opt.gait.export import header

    assert "slope of 3 deg" in header(["cyclic_ssp"], 100.0, "d", math.radians(3.0))
    assert "slope" not in header(["cyclic_ssp"], 100.0, "d")


def test_the_slope_example_loads_and_its_postures_are_accepted():
    """examples/slope_walk.toml: a -3 degree walk (its solve is benchmarks/bench_slopes.py's)."""
    from pathlib import Path

    from bip_opt.gait.sequence import walk_specs

    path = Path(__file__).resolve().parents[1] / "examples" / "slope_walk.toml"
    cfg = load_config(path)
    assert cfg.gait.slope_deg == -3.0
    specs = walk_specs(BipModel(slope_rad=cfg.gait.slope_rad), cfg)
    assert [s.name for s in specs] == ["start_ssp", "cyclic_dsp", "cyclic_ssp", "decel_dsp", "stop_ssp"]
