"""Force laws at their anchor points and branches (paper eq. 1-4; OpenSim BushingForce)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from neckjax.forces import bushing, external
from neckjax.forces import ligament as L

P = dict(rest_length=0.004, area=12.3e-6, toe_strain=0.27, E_toe=4.26e6, E_lin=8.52e6)


def fl(length, smooth=False):
    return L.force_length(length, P["rest_length"], P["area"], P["toe_strain"], P["E_toe"], P["E_lin"], smooth)


def test_zero_force_below_rest_length():
    for l in (0.0, 0.002, 0.0039999, 0.004):
        assert fl(l) == 0.0


def test_toe_and_linear_regions():
    l0, A, et, Et, El = P.values()
    for eps in (0.01, 0.1, 0.26):
        np.testing.assert_allclose(fl(l0 * (1 + eps)), A * Et * eps, rtol=1e-14)
    for eps in (0.28, 0.5, 1.0):
        np.testing.assert_allclose(fl(l0 * (1 + eps)), A * (Et * et + El * (eps - et)), rtol=1e-14)


def test_toe_linear_join_is_continuous_with_the_slopes_of_the_paper():
    l0, A, et, Et, El = P.values()
    h = 1e-9
    at = l0 * (1 + et)
    np.testing.assert_allclose(fl(at - h * l0), fl(at + h * l0), rtol=1e-7)
    np.testing.assert_allclose(fl(at), A * Et * et, rtol=1e-14)
    g = jax.grad(lambda x: fl(x))
    np.testing.assert_allclose(g(at - 1e-6 * l0) * l0, A * Et, rtol=1e-9)
    np.testing.assert_allclose(g(at + 1e-6 * l0) * l0, A * El, rtol=1e-9)


def test_rate_threshold_10mm_per_s():
    for v in (-1.0, 0.0, 0.005, 0.0099999, 0.01):
        assert L.force_velocity(v, 1.3) == 1.0
    np.testing.assert_allclose(L.force_velocity(0.1, 1.3), 1 + 1.3 * math.log(10.0), rtol=1e-14)
    np.testing.assert_allclose(L.force_velocity(0.1, 1.3, log_base=10.0), 2.3, rtol=1e-14)
    np.testing.assert_allclose(L.force_velocity(1.0, 1.5, log_base=10.0), 4.0, rtol=1e-14)
    assert abs(L.force_velocity(0.0100001, 1.3) - 1.0) < 2e-5  # continuous at the threshold


def test_ligament_force_is_the_product():
    l = P["rest_length"] * 1.1
    np.testing.assert_allclose(L.ligament_force(l, 0.2, *P.values(), 1.2), fl(l) * (1 + 1.2 * math.log(20.0)), rtol=1e-14)
    assert L.ligament_force(0.003, 5.0, *P.values(), 1.2) == 0.0  # slack stays slack at any rate


def test_smooth_variant_difference_is_bounded_and_local():
    """Smooth variant: equal to the exact law outside the blend bands; inside, the gap is at most
    A E 3 delta / 16 (strain blends) and m 3 delta / 16 / ln b (rate blend)."""
    l0, A, et, Et, El = P.values()
    eps = np.linspace(-0.05, 0.6, 20001)
    exact, smooth = fl(l0 * (1 + eps)), fl(l0 * (1 + eps), smooth=True)
    d = L.SMOOTH_STRAIN
    far = (np.abs(eps) > d) & (np.abs(eps - et) > d)
    assert np.abs(exact - smooth)[far].max() < 1e-12
    gap = np.abs(exact - smooth).max()
    assert gap <= A * max(Et, abs(El - Et)) * d * 3 / 16 * (1 + 1e-9)
    v = np.exp(np.linspace(-1, 3, 4001)) * L.QUASI_STATIC_RATE
    ge = np.abs(L.force_velocity(v, 1.3) - L.force_velocity(v, 1.3, smooth=True))
    assert ge.max() <= 1.3 * L.SMOOTH_LOG_RATE * 3 / 16 * (1 + 1e-9)
    assert ge[np.abs(np.log(v / L.QUASI_STATIC_RATE)) > L.SMOOTH_LOG_RATE].max() < 1e-12
    print(f"smooth-vs-exact max gap: force-length {gap:.3e} N, rate factor {ge.max():.3e}")


def test_smooth_ramp_is_c2():
    """The blend meets 0 and x with equal value, slope and curvature at -delta and +delta."""
    d = 0.01
    r = lambda x: L.ramp(x, d)  # noqa: E731
    r1, r2 = jax.grad(r), jax.grad(jax.grad(r))
    for edge, (v, s1) in ((-d, (0.0, 0.0)), (d, (d, 1.0))):
        for x in (edge * (1 - 1e-9), edge * (1 + 1e-9)):
            assert abs(float(r(x)) - v) < 1e-10 and abs(float(r1(x)) - s1) < 1e-7 and abs(float(r2(x))) < 1e-5


def test_smooth_variant_is_c1():
    l0, et = P["rest_length"], P["toe_strain"]
    g = jax.vmap(jax.grad(lambda x: fl(x, smooth=True)))
    for kink in (0.0, et, -L.SMOOTH_STRAIN, L.SMOOTH_STRAIN, et + L.SMOOTH_STRAIN):
        x = l0 * (1 + kink + np.array([-1e-9, 1e-9]))
        a, b = g(jnp.asarray(x))
        assert abs(a - b) < 1e-3 * abs(g(jnp.asarray([l0 * 1.5]))[0])
    gv = jax.grad(lambda v: L.force_velocity(v, 1.3, smooth=True))
    for v in L.QUASI_STATIC_RATE * np.exp([-0.1, 0.1, 0.0]):
        assert abs(gv(v * (1 - 1e-9)) - gv(v * (1 + 1e-9))) < 1e-3 * gv(0.05)


def test_ligament_gradients_match_finite_differences():
    f = lambda l, v, E: L.ligament_force(l, v, 0.004, 12e-6, 0.27, 4e6, E, 1.3)  # noqa: E731
    check_grads(f, (0.0046, 0.05, 8e6), order=1, modes=("fwd", "rev"), eps=1e-7)
    check_grads(f, (0.0055, 0.2, 8e6), order=1, modes=("fwd", "rev"), eps=1e-7)


def test_bushing_euler_angles_roundtrip():
    from neckjax.core.spatial import euler_xyz

    for a in ([0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [-0.5, 0.4, 1.0]):
        np.testing.assert_allclose(bushing.body_fixed_xyz(euler_xyz(jnp.asarray(a))), a, atol=1e-15)
    np.testing.assert_allclose(bushing.bushing_energy(jnp.asarray([0.1, 0.2, 0.0]), jnp.asarray([2.0, 1.0, 5.0])), 0.03, rtol=1e-15)


def test_external_load_interpolates_and_is_zero_outside():
    t = jnp.asarray([0.03, 0.04, 0.05])
    f = jnp.asarray([[10.0, 0, 0], [20.0, 0, -2], [0.0, 0, 0]])
    np.testing.assert_allclose(external.load_force(0.035, t, f), [15.0, 0, -1.0])
    np.testing.assert_allclose(external.load_force(0.02, t, f), [0, 0, 0])
    np.testing.assert_allclose(external.load_force(0.06, t, f), [0, 0, 0])
    np.testing.assert_allclose(external.load_force(0.03, t, f), [10.0, 0, 0])


def test_external_load_equals_jnp_interp():
    """The load's interpolation equals jnp.interp per component, to round-off, at random times, at
    every sample, outside the samples and at repeated sample times (the study pads its loads with
    copies of the last sample); its derivatives in t and in the samples too."""
    rng = np.random.default_rng(1)
    times = np.sort(rng.uniform(0.0, 0.3, 200))
    times[50] = times[49]
    times = np.concatenate([times, np.repeat(times[-1:], 4)])
    forces = rng.normal(size=(len(times), 3))
    ts = np.concatenate([rng.uniform(-0.05, 0.35, 500), times])

    def interp(t, f):
        return jnp.stack([jnp.interp(t, times, f[:, k], left=0.0, right=0.0) for k in range(3)], axis=-1)

    ours = jax.jit(jax.vmap(lambda t: external.load_force(t, times, forces)))(ts)  # compiled, as in a solve
    np.testing.assert_allclose(ours, jax.jit(jax.vmap(lambda t: interp(t, forces)))(ts), rtol=0, atol=1e-15)
    dt = jax.jit(jax.vmap(jax.grad(lambda t: external.load_force(t, times, forces).sum())))(ts)
    np.testing.assert_allclose(dt, jax.jit(jax.vmap(jax.grad(lambda t: interp(t, forces).sum())))(ts), rtol=1e-12,
                               atol=1e-12)
    df = jax.jit(jax.grad(lambda f: jax.vmap(lambda t: external.load_force(t, times, f))(ts).sum()))(forces)
    np.testing.assert_allclose(df, jax.jit(jax.grad(lambda f: jax.vmap(lambda t: interp(t, f))(ts).sum()))(forces),
                               rtol=0, atol=1e-13)
