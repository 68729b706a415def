"""QuadParams: construction, validation, presets and derived quantities against independent formulas."""

import math

import pytest
import torch

from diffquad import GRAVITY, QuadParams, attach_point_mass
from diffquad.core.vehicles import PRESETS


def paper_G(l, beta, kt, ktau):
    """The paper's eq. (6), typed in independently."""
    s, c, r = l * math.sin(beta), l * math.cos(beta), ktau / kt
    return torch.tensor(
        [[1, 1, 1, 1], [s, -s, -s, s], [-c, -c, c, c], [r, -r, r, -r]], dtype=torch.float64
    )


@pytest.mark.parametrize("name", list(PRESETS))
def test_allocation_matrix_is_the_papers_G(name):
    p = QuadParams.preset(name, batch=2, dtype=torch.float64)
    v = PRESETS[name]
    G = paper_G(v["arm_length"], v["beta"], v["k_thrust"], v["k_torque"])
    torch.testing.assert_close(p.allocation_matrix(), G.expand(2, 4, 4), rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(p.allocation_matrix_inv() @ G, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))


def test_large_quad_is_table_I():
    p = QuadParams.large_quad(dtype=torch.float64)
    assert p.mass.item() == 0.75 and p.arm_length.item() == 0.166
    torch.testing.assert_close(p.inertia[0], torch.diag(torch.tensor([0.0047, 0.005, 0.0074], dtype=torch.float64)))
    torch.testing.assert_close(p.drag[0], torch.full((3,), 0.62, dtype=torch.float64))
    assert p.k_thrust.item() == 7.64e-6 and p.k_torque.item() == 1.07e-7
    assert p.tau_motor.item() == 0.01 and p.omega_max.item() == 1000.0
    assert math.isclose(p.beta.item(), math.pi / 4)
    # absent terms default to zero, rotors nominal, COM centred
    for f in ("rotor_drag", "drag_quad", "com"):
        assert (getattr(p, f) == 0).all()
    assert (p.k_flap == 0).all() and (p.rotor_lift == 0).all() and (p.motor_eff == 1).all()


def test_hover_speed_formula():
    p = QuadParams.large_quad(batch=3, dtype=torch.float64)
    w = math.sqrt(0.75 * GRAVITY / (4 * 7.64e-6))
    torch.testing.assert_close(p.hover_omega(), torch.full((3,), w, dtype=torch.float64))
    torch.testing.assert_close(p.hover_rotor_speeds(), torch.full((3, 4), w, dtype=torch.float64))
    assert math.isclose(p.max_thrust()[0].item(), 4 * 7.64e-6 * 1000.0**2)


def test_from_dict_scalars_lists_per_env_and_grad():
    mass = torch.tensor([0.7, 0.8], dtype=torch.float64, requires_grad=True)
    p = QuadParams.from_dict(
        {"mass": mass, "inertia": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.02]], "arm_length": 0.2,
         "k_thrust": 1e-5, "k_torque": 1e-7, "tau_motor": 0.02, "omega_max": 900, "drag": [0.1, 0.2, 0.3]},
        dtype=torch.float64,
    )
    assert p.batch_size == 2 and p.dtype == torch.float64
    assert p.inertia.shape == (2, 3, 3) and p.drag.shape == (2, 3)
    p.hover_omega().sum().backward()
    assert mass.grad is not None and torch.isfinite(mass.grad).all()
    # per-env diagonal inertia and default float32
    q = QuadParams.from_dict({**PRESETS["large_quad"], "inertia": [[1e-3, 2e-3, 3e-3]] * 5})
    assert q.batch_size == 5 and q.dtype == torch.float32
    torch.testing.assert_close(q.inertia[4].diagonal(), torch.tensor([1e-3, 2e-3, 3e-3]))


@pytest.mark.parametrize(
    "change, field",
    [
        ({"mass": -1.0}, "mass"),
        ({"mass": float("nan")}, "mass"),
        ({"inertia": [1.0, 2.0]}, "inertia"),
        ({"inertia": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}, "inertia"),
        ({"drag": [0.1, 0.1]}, "drag"),
        ({"k_thrust": 0.0}, "k_thrust"),
        ({"motor_eff": [1, 1, -0.1, 1]}, "motor_eff"),
        ({"omega_min": 2000.0}, "omega_min"),
        ({"arm_length": [0.1, 0.2, float("inf")]}, "arm_length"),
        ({"tau_motor": "fast"}, "tau_motor"),
    ],
)
def test_bad_values_name_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        QuadParams.from_dict({**PRESETS["large_quad"], **change})


def test_unknown_and_missing_fields():
    with pytest.raises(ValueError, match="massy"):
        QuadParams.from_dict({**PRESETS["large_quad"], "massy": 1.0})
    d = dict(PRESETS["large_quad"])
    del d["k_thrust"]
    with pytest.raises(ValueError, match="k_thrust"):
        QuadParams.from_dict(d)
    with pytest.raises(ValueError, match="vehicle"):
        QuadParams.preset("jumbo")


def test_indexing_expand_to_cat():
    p = QuadParams.large_quad(batch=1)
    e = p.expand(6)
    assert e.batch_size == 6
    sub = e[torch.tensor([1, 3])]
    assert sub.batch_size == 2
    d = e.to(dtype=torch.float64)
    assert d.inertia.dtype == torch.float64
    c = QuadParams.cat([p, QuadParams.crazyflie()])
    assert c.batch_size == 2 and c.mass[1].item() == pytest.approx(0.03)


def test_point_mass_parallel_axis():
    """attach_point_mass against a hand computation for an offset payload."""
    p = QuadParams.large_quad(dtype=torch.float64)
    mp, r = 0.3, torch.tensor([[0.05, -0.02, 0.03]], dtype=torch.float64)
    q = attach_point_mass(p, torch.tensor([mp], dtype=torch.float64), r)
    m = 0.75
    c = mp * r[0] / (m + mp)
    assert q.mass.item() == pytest.approx(m + mp)
    torch.testing.assert_close(q.com[0], c)
    J0 = torch.diag(torch.tensor([0.0047, 0.005, 0.0074], dtype=torch.float64))

    def steiner(mass, d):
        return mass * (d.dot(d) * torch.eye(3, dtype=torch.float64) - torch.outer(d, d))

    torch.testing.assert_close(q.inertia[0], J0 + steiner(m, -c) + steiner(mp, r[0] - c))
    # zero payload changes nothing
    z = attach_point_mass(p, torch.zeros(1, dtype=torch.float64), r)
    for f in ("mass", "com", "inertia"):
        torch.testing.assert_close(getattr(z, f), getattr(p, f))
