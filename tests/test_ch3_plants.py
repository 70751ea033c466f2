"""Chapter 3 plants: Euler–Lagrange consistency (Properties 1–2, energy), active-space form, quasi-static range."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.plants import FootLeg, OverheadCrane

PLANTS = [FootLeg(c_g=0.0), OverheadCrane()]


def _random_states(plant, key, num=16):
    k1, k2, k3 = jax.random.split(key, 3)
    n = plant.num_dof
    q = 0.6 * jax.random.normal(k1, (num, n))
    return q, jax.random.normal(k2, (num, n)), jax.random.normal(k3, (num, n))


@pytest.mark.parametrize("plant", PLANTS, ids=["foot_leg", "crane"])
def test_property_2_skew_symmetry_and_spd_mass_matrix(plant, getkey):
    q, qd, v = _random_states(plant, getkey())

    def quad(q, qd, v):
        S = plant.mass_matrix_rate(q, qd) - 2 * plant.coriolis_matrix(q, qd)
        return v @ S @ v, jnp.max(jnp.abs(S + S.T))

    value, sym = jax.jit(jax.vmap(quad))(q, qd, v)
    np.testing.assert_allclose(np.asarray(value), 0.0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(sym), 0.0, atol=1e-10)
    M = jax.jit(jax.vmap(lambda a: plant.mass_matrix(a)))(q)
    np.testing.assert_allclose(np.asarray(M), np.asarray(jnp.swapaxes(M, 1, 2)), atol=0)
    assert float(jnp.min(jnp.linalg.eigvalsh(M))) > 0


def test_foot_leg_matches_printed_3_63_terms():
    p = FootLeg(c_g=0.0)
    q, qd = jnp.array([0.01, 0.1, -0.2]), jnp.array([0.3, -0.5, 0.7])
    phi = q[1] + q[2]
    ml = p.m_l * p.l_cm
    # C q̇: only the y row, −m_l l_cm cos φ (θ̇ + α̇)²; the printed C_u gives the same product (spec §7.1).
    expected_cqd = jnp.array([-ml * jnp.cos(phi) * (qd[1] + qd[2]) ** 2, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(jax.jit(lambda a, b: p.coriolis_matrix(a, b))(q, qd) @ qd), np.asarray(expected_cqd), atol=1e-12)
    printed = jnp.zeros((3, 3)).at[0, 1].set(-ml * jnp.cos(phi) * (qd[1] + 2 * qd[2])).at[0, 2].set(-ml * jnp.cos(phi) * qd[2])
    np.testing.assert_allclose(np.asarray(printed @ qd), np.asarray(expected_cqd), atol=1e-12)
    S = jax.jit(lambda a, b: p.mass_matrix_rate(a, b))(q, qd) - 2 * printed
    assert float(jnp.max(jnp.abs(S + S.T))) > 1e-3  # the printed factorisation violates Property 2 (§10 item 5)
    expected_phi = jnp.array([p.g * (p.m_f + p.m_l) + 2 * p.k * q[0],
                              p.k * p.delta**2 * jnp.sin(2 * q[1]) - p.g * ml * jnp.sin(phi), -p.g * ml * jnp.sin(phi)])
    np.testing.assert_allclose(np.asarray(jax.jit(lambda a, b: p.generalized_forces(a, b))(q, qd)), np.asarray(expected_phi), rtol=1e-12)


def _rk4_energy(plant, x0, dt=1e-3, steps=2000):
    f = lambda x: plant.vector_field(0.0, x, jnp.zeros(plant.input_dim), jnp.zeros(plant.disturbance_dim))

    def step(x, _):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, plant.energy(x)

    return jax.jit(lambda x0: jax.lax.scan(step, x0, None, length=steps)[1])(x0)


@pytest.mark.parametrize("plant, x0", [(FootLeg(c_g=0.0), [0.0, 0.05, -0.1, 0.1, 0.0, 0.5]),
                                       (OverheadCrane(), [-0.3, 0.4, 0.5, 0.2])], ids=["foot_leg", "crane"])
def test_energy_is_conserved_with_zero_torque(plant, x0):
    x0 = jnp.asarray(x0)
    energy = np.asarray(_rk4_energy(plant, x0))
    e0 = float(plant.energy(x0))
    assert np.max(np.abs(energy - e0)) < 1e-6 * max(1.0, abs(e0))
    assert np.max(np.abs(energy - e0)) > 0  # the test integrates something


def test_ground_damping_dissipates_energy():
    plant = FootLeg()
    energy = np.asarray(_rk4_energy(plant, jnp.array([0.0, 0.05, -0.1, 0.1, 0.0, 0.5])))
    assert np.all(np.diff(energy) <= 1e-9) and energy[-1] < energy[0] - 1.0


@pytest.mark.parametrize("plant", [FootLeg(), OverheadCrane()], ids=["foot_leg", "crane"])
def test_active_space_form_matches_the_dynamics(plant, getkey):
    """(3.5)–(3.12): q̈_a = f + B(u + d_a) along the true dynamics; Yϑ = f̄ = f (M_aa constant); ΨΥ + B0 u = q̈_a."""
    q, qd, _ = _random_states(plant, getkey(), num=8)
    u = jax.random.normal(getkey(), (8, plant.input_dim)) * 10
    d = jax.random.normal(getkey(), (8, plant.num_dof))
    l = plant.num_passive
    b0 = 0.7 * plant.control_map(q[0])

    def check(q, qd, u, d):
        qdd = plant.accelerations(q, qd, u, d)
        f = plant.active_drift(q, qd, qdd)
        B = plant.control_map(q)
        xi = plant.augmented_regressor(q, qd, qdd, u) @ plant.augmented_parameters(b0)
        return qdd[l:] - (f + B * (u + d[l:])), plant.regressor(q, qd, qdd) @ plant.parameters() - f, qdd[l:] - B * d[l:] - (xi + b0 * u)

    for err in jax.jit(jax.vmap(check))(q, qd, u, d):
        np.testing.assert_allclose(np.asarray(err), 0.0, atol=1e-9)


def test_quasi_static_range_is_0_27_rad():
    """(3.64)–(3.65) with the spec §9 parameters: α ∈ [−0.27, 0.27] rad."""
    plant = FootLeg()
    alpha_star = float(plant.stabilisation_range())
    assert abs(alpha_star - 0.27) < 0.005
    _, theta, Fr, Fl = plant.quasi_static_equilibrium(jnp.array([0.0, 0.175, alpha_star, alpha_star + 0.01, -alpha_star]))
    np.testing.assert_allclose(np.asarray(theta[:2]), [0.0, 0.1051], atol=2e-4)
    np.testing.assert_allclose(np.asarray(Fr[:2]), [186.39, 309.09], atol=0.05)
    assert abs(float(Fl[2])) < 1e-6 and float(Fl[3]) < 0 and abs(float(Fr[4])) < 1e-6  # boundary and its mirror
    # Root of (3.64) solved: the residual is zero at the returned θ_e.
    residual = plant.k * plant.delta**2 * jnp.sin(2 * theta) - plant.g * plant.l_cm * plant.m_l * jnp.sin(theta + jnp.array([0.0, 0.175, alpha_star, alpha_star + 0.01, -alpha_star]))
    np.testing.assert_allclose(np.asarray(residual), 0.0, atol=1e-8)
    assert abs(float(FootLeg(k=1.05 * 5850.0).stabilisation_range()) - 0.278) < 0.002  # spec: ±5 % on k


def test_loop_gains_and_nominal_values():
    np.testing.assert_allclose(float(FootLeg().loop_gain(jnp.zeros(3))[0, 0]), 4.0, rtol=1e-12)
    np.testing.assert_allclose(float(OverheadCrane().loop_gain(jnp.zeros(2))[0, 0]), 0.2, rtol=1e-12)
    nominal = FootLeg().scaled(1 / 1.4)
    np.testing.assert_allclose(float(nominal.control_map(jnp.zeros(3))[0]), 0.18441, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(nominal.parameters()), [1.0, 1.6935], rtol=1e-4)
    np.testing.assert_allclose(float(OverheadCrane().scaled(0.5).parameters()[0]), 0.083333, rtol=1e-4)


@pytest.mark.parametrize("cls, kwargs, match", [(FootLeg, dict(k=-1.0), "k"), (FootLeg, dict(m_l=jnp.ones(2)), "m_l"),
                                                (OverheadCrane, dict(length=0.0), "length")])
def test_plants_reject_bad_parameters(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)
