"""gait.breakdown.phase_breakdown against hand-computed integrals."""

import numpy as np
import pytest

from bip_opt.gait.breakdown import phase_breakdown


def test_energy_by_joint_and_time_and_the_held_bounds():
    t = np.linspace(0.0, 1.0, 4001)
    tau = np.zeros((t.size, 6))
    rates = np.zeros((t.size, 6))
    tau[:, 0], rates[:, 0] = 250.0, 2.0  # at the bound the whole time: 500 J, all positive
    tau[:, 1], rates[:, 1] = -100.0, np.cos(2 * np.pi * t)  # power -100 cos: |.| 200/pi, +-100/pi
    rear = np.zeros((t.size, 3))
    rear[:, 1], rear[:, 2] = 5.0, 500.0  # the heel at the 5 N margin throughout
    rear[:, 0] = np.where(t <= 0.5, 0.5 * 505.0, 0.0)  # the friction cone (f = 0.5) held for half the time
    front = np.zeros((t.size, 3))  # no front foot (single support)
    out = phase_breakdown({"t": t, "tau": tau, "joint_rates": rates, "contact_rear": rear, "contact_front": front},
                          [f"j{i}" for i in range(6)], 250.0, 5.0, 0.5, 1000.0, slices=4)
    j0, j1 = out["by_joint"]["j0"], out["by_joint"]["j1"]
    assert j0["energy_J"] == pytest.approx(500.0) and j0["negative_work_J"] == 0.0
    assert j0["time_at_torque_bound_s"] == pytest.approx(1.0) and j1["time_at_torque_bound_s"] == 0.0
    assert j1["energy_J"] == pytest.approx(200 / np.pi, rel=1e-5)
    assert j1["positive_work_J"] == pytest.approx(100 / np.pi, rel=1e-5)
    assert j1["negative_work_J"] == pytest.approx(-100 / np.pi, rel=1e-5)
    assert out["energy_J"] == pytest.approx(500 + 200 / np.pi, rel=1e-6)
    # by time: 125 J of joint 0 in each quarter, and |100 cos| integrates to 50/pi per quarter
    assert [s["energy_J"] for s in out["by_time"]] == pytest.approx([125 + 50 / np.pi] * 4, rel=1e-5)
    assert out["contacts"]["rear_heel_at_normal_force_margin_s"] == pytest.approx(1.0)
    assert out["contacts"]["rear_tip_at_normal_force_margin_s"] == 0.0
    assert out["contacts"]["rear_friction_cone_s"] == pytest.approx(0.5, abs=1e-3)
    assert not any(k.startswith("front") for k in out["contacts"])
