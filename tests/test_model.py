"""The PCC model: generated code current and exact, Jacobians, energy, equilibrium, stability."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.optimize
import sympy as sp

from model import derive_pcc, dynamics, pcc_generated
from model.discretize import expm2, phi1_2, step
from model.parameters import NOMINAL, PSI_TO_PA, JointParameters
from model.sensor_geometry import (
    accel_angle_rad,
    tip_acceleration_mps2,
    tip_position_m,
    wire_angle_rad,
    wire_lengths_m,
)

P = NOMINAL
Q_GRID = [0.0, 1e-8, -1e-8, 1e-4, -0.01, 0.2, -0.37, 0.4999, 0.5, 0.5001, 0.8, 0.999999, 1.0,
          -1.000001, 1.4, -2.2, 3.0]


@pytest.fixture(scope="module")
def derived():
    return derive_pcc.derive()


def test_generated_module_is_current():
    assert derive_pcc.OUTPUT.read_text() == derive_pcc.render(), (
        "model/pcc_generated.py is stale: run python -m model.derive_pcc"
    )


@pytest.mark.parametrize("name", sorted(derive_pcc.DOCS))
def test_generated_functions_match_high_precision(derived, name):
    """Closed form and series branch alike, against the symbolic expression in 100 digits."""
    q = sp.Symbol("q", real=True)
    reference = sp.lambdify(q, derived[name], "mpmath")
    mpmath.mp.dps = 100  # the closed form cancels like q^-6: 1e-8 needs 48 digits more
    fn = getattr(pcc_generated, name)
    for value in Q_GRID:
        exact = float(mpmath.limit(reference, 0) if value == 0.0 else reference(mpmath.mpf(value)))
        got = fn(value)
        assert math.isfinite(got)
        assert got == pytest.approx(exact, rel=1e-12, abs=1e-15), (name, value)


@pytest.mark.parametrize("combined", sorted(derive_pcc.COMBINED))
def test_combined_terms_equal_the_single_functions(combined):
    """They switch to the closed form earlier (|q| >= 0.5), where M'' is good to ~1e-12."""
    names = derive_pcc.COMBINED[combined]
    for q in Q_GRID + [0.6, -0.75, 0.9]:
        together = getattr(pcc_generated, combined)(q)
        for name, value in zip(names, together, strict=True):
            assert value == pytest.approx(getattr(pcc_generated, name)(q), rel=1e-11, abs=1e-16)


def test_series_and_closed_form_meet_at_the_switch():
    for name, q_switch in pcc_generated.Q_SERIES.items():
        fn = getattr(pcc_generated, name)
        below = fn(math.nextafter(q_switch, 0.0))
        at = fn(q_switch)
        assert below == pytest.approx(at, rel=1e-13, abs=1e-16), name


def test_values_at_zero_match_hand_derivation():
    # M(0) = Izz/4 + m L^2/16 (the chord's midpoint at L/2 turning at q_dot/2), G'(0) = -m g L/6
    m0 = P.izz_kgm2 / 4 + P.mass_kg * P.length_m**2 / 16
    assert dynamics.inertia(0.0, P) == pytest.approx(m0)
    assert dynamics.gravity(0.0, P) == 0.0
    assert dynamics.gravity_dq(0.0, P) == pytest.approx(
        -P.mass_kg * P.gravity_mps2 * P.length_m / 6
    )


def test_gravity_matches_appendix_b_with_b_zero():
    # B.3: G = -(m g / (2 q^2)) (L sin q + b q^2 cos q - L q cos q), with b = 0
    for q in [0.3, -0.7, 1.2, 2.0]:
        b3 = -(P.mass_kg * P.gravity_mps2 / (2 * q * q)) * (
            P.length_m * math.sin(q) - P.length_m * q * math.cos(q)
        )
        assert dynamics.gravity(q, P) == pytest.approx(b3, rel=1e-12)


def _central(fn, x, h):
    return (fn(x + h) - fn(x - h)) / (2 * h)


@pytest.mark.parametrize("q", [0.0, 1e-8, -1e-8, 0.05, 0.5, -0.5, 0.9999, 1.2, -1.7])
@pytest.mark.parametrize("qd", [0.0, 0.8, -2.5])
def test_jacobians_against_finite_differences(q, qd):
    u = (3000.0, 12000.0, 150000.0)
    _, a, b_row = dynamics.jacobians((q, qd), u, P)
    h = 1e-6
    fq = _central(lambda v: dynamics.dynamics((v, qd), u, P)[1], q, h)
    fqd = _central(lambda v: dynamics.dynamics((q, v), u, P)[1], qd, h)
    assert a[0] == (0.0, 1.0)
    assert a[1][0] == pytest.approx(fq, rel=1e-6, abs=1e-6)
    assert a[1][1] == pytest.approx(fqd, rel=1e-6, abs=1e-6)
    for i in range(3):
        def fu(v, i=i):
            uu = list(u)
            uu[i] = v
            return dynamics.dynamics((q, qd), tuple(uu), P)[1]

        assert b_row[i] == pytest.approx(_central(fu, u[i], 10.0), rel=1e-7)


def test_jacobian_at_rest_is_the_linear_oscillator():
    _, a, b_row = dynamics.jacobians((0.0, 0.0), (0.0, 0.0, 0.0), P)
    m0 = dynamics.inertia(0.0, P)
    assert a[1][0] == pytest.approx(-(P.stiffness_nm_per_rad + dynamics.gravity_dq(0.0, P)) / m0)
    assert a[1][1] == pytest.approx(-P.damping_nms_per_rad / m0)
    assert b_row[2] == pytest.approx(P.alpha_nm_per_pa / m0)
    assert b_row[0] == b_row[1] == pytest.approx(-0.5 * P.alpha_nm_per_pa / m0)


def test_energy_conserved_without_damping_or_pressure():
    p = JointParameters(damping_nms_per_rad=0.0)

    def rhs(_t, y):
        return dynamics.dynamics((y[0], y[1]), (0.0, 0.0, 0.0), p)

    def energy(y):
        return dynamics.kinetic_energy(y[0], y[1], p) + dynamics.potential_energy(y[0], p)

    y0 = [0.9, -1.5]
    sol = scipy.integrate.solve_ivp(rhs, (0, 10), y0, method="DOP853", rtol=1e-11, atol=1e-12,
                                    dense_output=True)
    e0 = energy(y0)
    drift = max(abs(energy(sol.sol(t)) - e0) for t in np.linspace(0, 10, 400))
    assert drift < 1e-8 * abs(e0)
    assert np.ptp(sol.y[0]) > 1.0  # it really swung


@pytest.mark.parametrize("p3_psi", [5.0, 25.0, 35.0])
def test_static_equilibrium_matches_torque_balance(p3_psi):
    u = (0.0, 0.0, p3_psi * PSI_TO_PA)
    tau = dynamics.bending_torque(u, P)
    q_star = scipy.optimize.brentq(lambda q: dynamics.static_torque_balance(q, P) - tau, 0, 3)
    x = (0.0, 0.0)
    for _ in range(2400):  # 120 s at 50 ms: many of the slow time constant (about 2.2 s)
        x, _, _ = step(x, u, 0.05, P)
    assert x[0] == pytest.approx(q_star, abs=1e-9)
    assert abs(x[1]) < 1e-9


def test_25_psi_bends_about_half_a_radian():
    tau = dynamics.bending_torque((0.0, 0.0, 25 * PSI_TO_PA), P)
    q_star = scipy.optimize.brentq(lambda q: dynamics.static_torque_balance(q, P) - tau, 0, 3)
    assert 0.45 < q_star < 0.65


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.0997, 0.123, 0.125])
def test_discrete_step_stays_bounded_and_converges(dt):
    u = (0.0, 0.0, 35 * PSI_TO_PA)
    x = (-1.0, 20.0)
    for _ in range(int(60 / dt)):
        x, f, _ = step(x, u, dt, P)
        assert abs(x[0]) < 5 and abs(x[1]) < 100
    eig = np.abs(np.linalg.eigvals(np.array(f)))
    assert eig.max() < 1.0


def test_forward_euler_would_diverge_where_the_step_does_not():
    """DESIGN.md: Euler (eq 3.10) is unstable above 2 M / D; our step is not."""
    _, a, _ = dynamics.jacobians((0.0, 0.0), (0.0, 0.0, 0.0), P)
    dt = 0.123
    euler = np.eye(2) + dt * np.array(a)
    assert np.abs(np.linalg.eigvals(euler)).max() > 1.0
    _, f, _ = step((0.0, 0.0), (0.0, 0.0, 0.0), dt, P)
    assert np.abs(np.linalg.eigvals(np.array(f))).max() < 1.0


def test_step_converges_to_rk4_at_second_order():
    u = (0.0, 0.0, 20 * PSI_TO_PA)
    x0 = (0.2, 0.5)

    def rhs(_t, y):
        return dynamics.dynamics((y[0], y[1]), u, P)

    ref = scipy.integrate.solve_ivp(rhs, (0, 0.1), x0, method="DOP853", rtol=1e-12, atol=1e-13)
    errors = []
    for n in (10, 20, 40):
        x = x0
        for _ in range(n):
            x, _, _ = step(x, u, 0.1 / n, P)
        errors.append(abs(x[0] - ref.y[0, -1]))
    assert errors[0] / errors[1] > 3.5 and errors[1] / errors[2] > 3.5


def test_step_jacobian_is_exact_for_the_linearisation():
    """F = exp(A dt) and Gamma = dt phi1(A dt) B, checked against scipy's expm."""
    x, u, dt = (0.4, -0.3), (1000.0, 0.0, 90000.0), 0.05
    _, a, b_row = dynamics.jacobians(x, u, P)
    _, f, gamma = step(x, u, dt, P)
    aug = np.zeros((5, 5))
    aug[:2, :2] = np.array(a) * dt
    aug[:2, 2:] = np.array([[0.0, 0.0, 0.0], list(b_row)]) * dt
    e = scipy.linalg.expm(aug)
    np.testing.assert_allclose(np.array(f), e[:2, :2], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.array(gamma), e[:2, 2:], rtol=1e-10, atol=1e-16)


def test_matrix_functions_against_scipy():
    rng = np.random.default_rng(7)
    cases = [np.zeros((2, 2)), np.eye(2) * 1e-9, np.array([[0.0, 1.0], [0.0, 0.0]]),
             np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[-3.0, 0.0], [0.0, -3.0000001]])]
    cases += [rng.normal(scale=s, size=(2, 2)) for s in (1e-4, 0.1, 1.0, 4.0) for _ in range(25)]
    for z in cases:
        zt = ((z[0, 0], z[0, 1]), (z[1, 0], z[1, 1]))
        aug = np.zeros((4, 4))
        aug[:2, :2] = z
        aug[:2, 2:] = np.eye(2)
        e = scipy.linalg.expm(aug)
        scale = max(1.0, np.abs(e).max())
        np.testing.assert_allclose(np.array(expm2(zt)), e[:2, :2], atol=1e-12 * scale)
        np.testing.assert_allclose(np.array(phi1_2(zt)), e[:2, 2:], atol=1e-12 * scale)


def test_chamber_map_signs():
    alpha = P.alpha_nm_per_pa
    assert dynamics.bending_torque((0, 0, 1e5), P) == pytest.approx(alpha * 1e5)
    assert dynamics.bending_torque((1e5, 0, 0), P) == pytest.approx(-0.5 * alpha * 1e5)
    assert dynamics.bending_torque((1e5, 1e5, 1e5), P) == pytest.approx(0.0, abs=1e-12)


def test_coriolis_is_half_the_inertia_slope_times_the_rate():
    for q, qd in [(0.0, 1.0), (0.4, -2.0), (1.3, 0.5)]:
        assert dynamics.coriolis(q, qd, P) == pytest.approx(0.5 * dynamics.inertia_dq(q, P) * qd)


def test_thesis_tilt_is_the_default_mount():
    from model.sensor_geometry import THESIS_MOUNT, accel_tilt_rad

    for a in [(0.0, -3.0, 9.0), (0.5, 2.0, 9.5), (0.0, -9.8, 0.1)]:
        assert accel_tilt_rad(a) == pytest.approx(THESIS_MOUNT.tilt_rad(a), abs=1e-15)


def test_sensor_geometry():
    for q in [0.0, 0.3, -0.8]:
        l1, l2 = wire_lengths_m(q, 0.17, 0.025)
        assert wire_angle_rad(l1, l2, 0.025) == pytest.approx(q, abs=1e-15)
        # tip IMU rotated by q about the bending (x) axis relative to the base IMU
        g = 9.8
        base = (0.0, 0.0, g)
        tip = (0.0, -g * math.sin(q), g * math.cos(q))
        assert accel_angle_rad(base, tip) == pytest.approx(q, abs=1e-12)
    assert tip_position_m(0.0, 0.17) == pytest.approx((0.0, -0.17))


def test_tip_acceleration_against_finite_differences():
    length = 0.17

    def q_of(t):
        return 0.6 * math.sin(1.3 * t) + 0.1

    t, h = 0.7, 1e-4
    q = q_of(t)
    qd = _central(q_of, t, h)
    qdd = (q_of(t + h) - 2 * q + q_of(t - h)) / h**2
    ax, ay = tip_acceleration_mps2(q, qd, qdd, length)
    px = [tip_position_m(q_of(t + k * h), length)[0] for k in (-1, 0, 1)]
    py = [tip_position_m(q_of(t + k * h), length)[1] for k in (-1, 0, 1)]
    assert ax == pytest.approx((px[0] - 2 * px[1] + px[2]) / h**2, rel=1e-4)
    assert ay == pytest.approx((py[0] - 2 * py[1] + py[2]) / h**2, rel=1e-4)


def test_parameters_reject_nonsense():
    with pytest.raises(ValueError, match="mass_kg"):
        JointParameters(mass_kg=0.0)
    scaled = P.scaled(stiffness=1.1, damping=0.85, alpha=0.95)
    assert scaled.stiffness_nm_per_rad == pytest.approx(1.1 * P.stiffness_nm_per_rad)
    assert P.alpha_nm_per_pa == pytest.approx(1.2634e-6)


@pytest.mark.parametrize("q", [0.0, 1e-8, 0.3, -0.9, 1.5])
@pytest.mark.parametrize("qd", [0.0, 1.2])
@pytest.mark.parametrize("dt", [0.001, 0.01, 0.125])
def test_flat_prediction_equals_step(q, qd, dt):
    from model.discretize import predict_state

    u = (1000.0, 0.0, 150000.0)
    x_next, f, _ = step((q, qd), u, dt, P)
    flat = predict_state(q, qd, u, dt, P)
    np.testing.assert_allclose(flat[:2], x_next, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(flat[2:], np.array(f).ravel(), rtol=1e-13, atol=1e-15)
