"""DeGrooteFregly2016 muscle law against analytic anchors, OpenSim 4.6, and finite differences.

The OpenSim values come from ``tests/data/opensim_muscle_reference.npz``, written by
``tests/opensim/make_muscle_reference.py`` (needs the opensim extra; this file does not).
Tolerances: the curves and the muscle-level forces agree with OpenSim to round-off (measured
<= 3e-13 relative), so they are checked at 1e-13 (curves) and 1e-12 (muscle level);
d fT/dt goes through the sinh of the inverse force-velocity curve and is checked at 1e-10;
the equilibrium fT at 1e-10 absolute, the tolerance of OpenSim's bisection.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from neckjax.forces import muscle as M
from neckjax.forces import muscle_curves as M_muscle_curves

REF = Path(__file__).resolve().parent / "data" / "opensim_muscle_reference.npz"


def _force(*a):
    """The compliant-tendon muscle's forces (first part of ``compliant_tendon``)."""
    return M.compliant_tendon(*a)[0]


def _rate(*a):
    """Its d fT / dt (second part)."""
    return M.compliant_tendon(*a)[1]


@pytest.fixture(scope="module")
def ref():
    with np.load(REF) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="module")
def states(ref):
    return {k.removeprefix("state_"): v for k, v in ref.items() if k.startswith("state_")}


def _params(s, mask):
    return [jnp.asarray(s[k][mask]) for k in
            ("F0", "l_opt", "l_ts", "alpha0", "vmax", "lMT", "vMT", "activation")]


FIELDS = [("total", "tendon_force"), ("active", "active_along"), ("passive", "passive_along"),
          ("fiber_length", "fiber_length"), ("fiber_velocity", "fiber_velocity"),
          ("pennation_angle", "pennation_angle")]


# --- Anchors -------------------------------------------------------------------------------
def test_curve_anchors():
    assert float(M_muscle_curves.active_force_length(1.0)) == pytest.approx(1.0, abs=1e-15)
    assert float(M_muscle_curves.active_force_length(1.0, width_scale=1.7)) == pytest.approx(1.0, abs=1e-15)
    assert float(M_muscle_curves.force_velocity(0.0)) == pytest.approx(1.0, abs=1e-15)
    assert float(M_muscle_curves.force_velocity(-1.0)) == pytest.approx(0.0, abs=1e-15)
    v = jnp.linspace(-1.0, 1.0, 41)
    # The curve flattens towards v = 1, which amplifies round-off in the round trip.
    np.testing.assert_allclose(M_muscle_curves.force_velocity_inverse(M_muscle_curves.force_velocity(v)), v, rtol=0, atol=5e-14)
    for e0 in (0.7, 0.6):
        assert float(M_muscle_curves.passive_force_length(1.0 + e0, e0)) == pytest.approx(1.0, abs=1e-15)
        assert float(M_muscle_curves.passive_force_length(M_muscle_curves.MIN_NORM_FIBER_LENGTH, e0)) == pytest.approx(
            0.0, abs=1e-16)
    for eT in (0.049, 0.033):
        assert float(M_muscle_curves.tendon_force_length(1.0 + eT, eT)) == pytest.approx(1.0, abs=1e-14)
        assert float(M_muscle_curves.tendon_force_length(1.0, eT)) == pytest.approx(0.0, abs=1e-16)
        f = jnp.linspace(-0.1, 5.0, 52)
        np.testing.assert_allclose(
            M_muscle_curves.tendon_force_length(M_muscle_curves.tendon_force_length_inverse(f, eT), eT), f, atol=1e-14)
        lT = jnp.linspace(0.95, 1.06, 12)
        np.testing.assert_allclose(jax.vmap(jax.grad(M_muscle_curves.tendon_force_length))(lT, eT * jnp.ones(12)),
                                   M_muscle_curves.tendon_force_length_derivative(lT, eT), rtol=1e-14)
    assert float(M_muscle_curves.tendon_stiffness_factor(0.049)) == pytest.approx(np.log(6.0) / 0.049, rel=1e-15)


def test_tendon_curve_below_slack_is_negative_not_zero():
    # OpenSim's curve is not clipped: it is 0 only at the slack length and tends to -c3 = -0.2.
    lT = jnp.linspace(0.5, 0.999, 20)
    f = M_muscle_curves.tendon_force_length(lT)
    assert np.all(f < 0) and np.all(f > -0.2)
    assert np.all(np.diff(f) > 0)


def test_passive_curve_is_zero_at_min_length_and_monotonic():
    l = jnp.linspace(0.1, 2.0, 50)
    assert np.all(np.diff(M_muscle_curves.passive_force_length(l)) > 0)
    assert float(M_muscle_curves.passive_force_length(0.1)) < 0


def test_pennation_helpers():
    lopt, a0 = 0.108, 0.2618
    w = M_muscle_curves.fiber_width(lopt, a0)
    lM, cos_a = M_muscle_curves.fiber_length_and_cos_pennation(lopt * np.cos(a0), w)
    assert float(lM) == pytest.approx(lopt, rel=1e-15)
    assert float(cos_a) == pytest.approx(np.cos(a0), rel=1e-15)
    assert float(M_muscle_curves.cos_pennation_angle(lM, w)) == pytest.approx(np.cos(a0), rel=1e-14)
    assert float(M_muscle_curves.pennation_angle(lM, w)) == pytest.approx(a0, rel=1e-14)
    # No NaN for a zero-width fibre at zero length, in value or gradient.
    g = jax.grad(lambda x: M_muscle_curves.fiber_length_and_cos_pennation(x, 0.0)[1])(0.0)
    assert np.isfinite(g)


# --- Curves against OpenSim ----------------------------------------------------------------
def test_curves_match_opensim(ref):
    tol = dict(rtol=1e-13, atol=1e-14)
    lM = ref["curve_lM_norm"]
    np.testing.assert_allclose(M_muscle_curves.active_force_length(lM), ref["curve_fL_w1"], **tol)
    np.testing.assert_allclose(M_muscle_curves.active_force_length(lM, 1.5), ref["curve_fL_w1.5"], **tol)
    np.testing.assert_allclose(M_muscle_curves.passive_force_length(lM, 0.7), ref["curve_fPE_e0.7"], **tol)
    np.testing.assert_allclose(M_muscle_curves.passive_force_length(lM, 0.6), ref["curve_fPE_e0.6"], **tol)
    np.testing.assert_allclose(M_muscle_curves.force_velocity(ref["curve_vM_norm"]), ref["curve_fV"], **tol)
    np.testing.assert_allclose(M_muscle_curves.force_velocity_inverse(ref["curve_fV_grid"]),
                               ref["curve_fV_inverse"], **tol)
    for eT in (0.049, 0.033):
        lT = ref["curve_lT_norm"]
        np.testing.assert_allclose(M_muscle_curves.tendon_force_length(lT, eT), ref[f"curve_fT_e{eT:g}"], **tol)
        np.testing.assert_allclose(M_muscle_curves.tendon_force_length_derivative(lT, eT),
                                   ref[f"curve_dfT_e{eT:g}"], **tol)
        np.testing.assert_allclose(M_muscle_curves.tendon_force_length_inverse(ref["curve_fT_grid"], eT),
                                   ref[f"curve_fT_inverse_e{eT:g}"], **tol)


def test_replaced_muscle_properties(ref):
    # What DeGrooteFregly2016Muscle.replaceMuscles gave the .osim's 72 muscles in OpenSim 4.6.
    assert ref["replaced_passive_strain"].shape == (72,)
    np.testing.assert_array_equal(ref["replaced_passive_strain"], M_muscle_curves.PASSIVE_STRAIN)
    np.testing.assert_array_equal(ref["replaced_tendon_strain"], M_muscle_curves.TENDON_STRAIN)
    np.testing.assert_array_equal(ref["replaced_vmax"], 10.0)
    np.testing.assert_array_equal(ref["replaced_width_scale"], 1.0)


# --- Muscle level against OpenSim ----------------------------------------------------------
def test_rigid_tendon_matches_opensim(states):
    s, m = states, states["rigid"]
    out = M.rigid_tendon_force(*_params(s, m), s["fiber_damping"][m])
    for field, key in FIELDS:
        np.testing.assert_allclose(getattr(out, field), s[key][m], rtol=1e-12, atol=1e-12,
                                   err_msg=field)
    np.testing.assert_allclose(out.total, out.active + out.passive, rtol=1e-14)


def test_compliant_tendon_matches_opensim(states):
    s, m = states, ~states["rigid"]
    args = (*_params(s, m), s["fT"][m], s["fiber_damping"][m])
    out = _force(*args)
    for field, key in FIELDS:
        np.testing.assert_allclose(getattr(out, field), s[key][m], rtol=1e-12, atol=1e-12,
                                   err_msg=field)
    np.testing.assert_allclose(_rate(*args), s["dfT_dt"][m],
                               rtol=1e-10, atol=1e-10)


def test_explicit_mode_leaves_damping_out_of_equilibrium(states):
    # OpenSim's explicit mode inverts f_V without the damping term, so the tendon force exceeds
    # the fibre force along the tendon by the damping force: F0 beta vM_norm cos(alpha).
    s, m = states, ~states["rigid"]
    damping = s["passive_along"][m] - s["passive_elastic_along"][m]
    np.testing.assert_allclose(s["tendon_force"][m] - s["active_along"][m] - s["passive_along"][m],
                               -damping, atol=1e-11)
    assert np.abs(damping[s["fiber_damping"][m] > 0]).max() > 1e-3
    out = _force(*_params(s, m), s["fT"][m], s["fiber_damping"][m])
    np.testing.assert_allclose(out.total - out.active - out.passive, -damping, atol=1e-11)


def test_equilibrium_matches_opensim(states):
    s, m = states, ~states["rigid"]
    p = _params(s, m)
    eq = M.compliant_tendon_equilibrium(*p[1:], s["fiber_damping"][m])
    ref = s["fT_equilibrium"][m]
    ok = ~np.isnan(ref)  # NaN where OpenSim threw: same sign at fT = 0 and 5
    assert ok.sum() > 300
    np.testing.assert_array_equal(np.asarray(eq.bracketed), ok)
    np.testing.assert_allclose(eq.fT[ok], ref[ok], rtol=0, atol=1e-10)
    assert np.abs(eq.residual[ok]).max() < 1e-13
    # At equilibrium (d fT/dt = 0 assumed) the explicit-mode derivative vanishes for vMT = 0.
    p0 = list(p)
    p0[6] = jnp.zeros_like(p[6])
    eq0 = M.compliant_tendon_equilibrium(*p0[1:], 0.0)
    ok0 = np.asarray(eq0.bracketed)
    dfT = _rate(*p0, eq0.fT)
    assert np.abs(np.asarray(dfT)[ok0]).max() < 1e-9


# --- Gradients against finite differences (float64) ------------------------------------------
def _grad_states(states, rigid, n=4):
    s = states
    m = np.flatnonzero((s["rigid"] == rigid) & (s["fiber_damping"] == 0.01)
                       & (rigid | ~np.isnan(s["fT_equilibrium"])))
    idx = m[np.linspace(0, m.size - 1, n).astype(int)]
    return {k: jnp.asarray(v[idx]) for k, v in s.items() if v.dtype.kind == "f"}


def test_rigid_tendon_gradients(states):
    s = _grad_states(states, True)
    keys = ("F0", "l_opt", "l_ts", "alpha0", "vmax", "lMT", "vMT", "activation",
            "fiber_damping")
    check_grads(M.rigid_tendon_force, [s[k] for k in keys], order=1, modes=("fwd", "rev"),
                eps=1e-6)


def test_compliant_tendon_gradients(states):
    s = _grad_states(states, False)
    keys = ("F0", "l_opt", "l_ts", "alpha0", "vmax", "lMT", "vMT", "activation", "fT",
            "fiber_damping")
    args = [s[k] for k in keys]
    check_grads(_force, args, order=1, modes=("fwd", "rev"), eps=1e-7)
    check_grads(_rate, args, order=1, modes=("fwd", "rev"),
                eps=1e-7)


def test_equilibrium_gradients(states):
    s = _grad_states(states, False)
    keys = ("l_opt", "l_ts", "alpha0", "vmax", "lMT", "vMT", "activation", "fiber_damping")
    check_grads(lambda *a: M.compliant_tendon_equilibrium(*a).fT, [s[k] for k in keys],
                order=1, modes=("fwd", "rev"), eps=1e-7)


# --- Batching, jit, dtype ------------------------------------------------------------------
def _seventy_two(states, rigid):
    s = states
    m = np.flatnonzero((s["rigid"] == rigid) & (rigid | ~np.isnan(s["fT_equilibrium"])))[:72]
    assert m.size == 72
    return {k: jnp.asarray(v[m]) for k, v in s.items() if v.dtype.kind == "f"}


def test_vmap_over_72_muscles(states):
    s = _seventy_two(states, True)
    keys = ("F0", "l_opt", "l_ts", "alpha0", "vmax", "lMT", "vMT", "activation",
            "fiber_damping")
    args = [s[k] for k in keys]
    batched = jax.jit(jax.vmap(M.rigid_tendon_force))(*args)
    direct = M.rigid_tendon_force(*args)
    assert batched.total.shape == (72,)
    # jit may fuse and reorder operations: agreement to round-off, not bitwise.
    for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(direct)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)

    c = _seventy_two(states, False)
    keys_c = (*keys[:8], "fT", "fiber_damping")
    args_c = [c[k] for k in keys_c]
    for fn in (_force, _rate):
        batched = jax.jit(jax.vmap(fn))(*args_c)
        direct = fn(*args_c)
        for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(direct)):
            assert a.shape == (72,)
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
    eq_args = [c[k] for k in keys_c if k not in ("F0", "fT")]
    eq_b = jax.jit(jax.vmap(M.compliant_tendon_equilibrium))(*eq_args)
    eq_d = M.compliant_tendon_equilibrium(*eq_args)
    assert eq_b.fT.shape == (72,)
    np.testing.assert_allclose(eq_b.fT, eq_d.fT, rtol=0, atol=1e-14)
    # Per-muscle gradients through the solver under vmap.
    g = jax.vmap(jax.grad(lambda *a: M.compliant_tendon_equilibrium(*a).fT, argnums=4))(*eq_args)
    assert g.shape == (72,) and np.all(np.isfinite(g))


def test_dtype_follows_inputs():
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    p = [f32(x) for x in (186.165, 0.108, 0.056123, 0.2618, 10.0, 0.17, 0.3, 0.5)]
    out = M.rigid_tendon_force(*p)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(out))
    out = _force(*p, f32(0.4))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(out))
    assert _rate(*p, f32(0.4)).dtype == jnp.float32
    eq = M.compliant_tendon_equilibrium(*p[1:])
    assert eq.fT.dtype == jnp.float32
    # float32 lands within float32 precision of the float64 solution.
    eq64 = M.compliant_tendon_equilibrium(*[jnp.asarray(x, jnp.float64) for x in p[1:]])
    assert abs(float(eq.fT) - float(eq64.fT)) < 1e-5
