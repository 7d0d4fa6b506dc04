"""Forward simulation: against OpenSim 4.6 (rate-dependent ligaments too), energy conservation, vmap = loop,
gradients = FD.

OpenSim references: tests/data/twin/<case>.json (the scenario) and .npz (the OpenSim 4.6 twin's
trajectory at 1 kHz, RungeKuttaMerson at accuracy 1e-9), written by
tests/opensim/make_trajectory_reference.py.
"""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

from neckjax import forces as F
from neckjax.dynamics import rigid_body as D
from neckjax.model.build import scale_model
from neckjax.simulate.ode import simulate, simulate_batch, stack
from neckjax.simulate.scenario import build_scenario

TRAJ_TOL = 1e-4  # rad, every coordinate, every output sample over 300 ms
CASES = {"passive": ["passive_posterior", "passive_lateral"], "rigid": ["rigid_posterior"],
         "compliant": ["compliant_posterior"],
         # the synthetic cohort's SYN03 relaxed lateral impact (its activation set and load), base geometry, 80
         # rate-dependent ligaments: OpenSim's ExpressionBasedPointToPointForce with eq. 1-4 (neckjax.opensim.twin)
         "rate_ligaments": ["rigid_lateral_ligaments_rate"]}


def load_case(model, name, **opts):
    spec = json.loads((DATA / "twin" / f"{name}.json").read_text())
    sc, opt, _ = build_scenario(model, spec)
    return sc, dataclasses.replace(opt, **opts), np.load(DATA / "twin" / f"{name}.npz")


@pytest.mark.parametrize("group", list(CASES))
def test_trajectories_equal_opensim(model, group):
    cases = [load_case(model, n, rtol=1e-8, atol=1e-10) for n in CASES[group]]
    opt = cases[0][1]
    traj = simulate_batch(model, stack([c[0] for c in cases]), opt)
    assert np.all(np.asarray(traj.result) == 0)
    for k, (name, (_, _, ref)) in enumerate(zip(CASES[group], cases)):
        assert tuple(ref["coordinates"]) == model.topology.coordinate_names
        err = np.abs(np.asarray(traj.q[k]) - ref["q"]).max()
        print(f"{name}: max |q - q_opensim| = {err:.2e} rad over {ref['q'].shape[0]} samples "
              f"(motion range {np.ptp(ref['q'], axis=0).max():.2f} rad)")
        assert err < TRAJ_TOL
        assert np.ptp(ref["q"], axis=0).max() > 0.1  # the case really moves
        if "q_quasi_static" in ref:  # and the rate law really matters in it (OpenSim with m_rate = 0)
            assert np.abs(ref["q"] - ref["q_quasi_static"]).max() > 1e-2


def test_load_breakpoints_end_steps_at_the_load_samples():
    """Options.load_breakpoints, analytic: y' = F(t), F a load linear between 40 random samples.
    With the breakpoints every sample time inside the window ends a step, so each step sees one
    linear piece, which Tsit5 integrates exactly: y(t1) equals the trapezoid integral of the
    samples to round-off. Without them steps cross the samples and y(t1) is off by more."""
    import types

    import diffrax

    from neckjax.forces import external
    from neckjax.simulate.ode import Options

    rng = np.random.default_rng(2)
    times = np.concatenate([[0.0], np.sort(rng.uniform(0.001, 0.099, 40)), [0.1]])
    forces = np.zeros((len(times), 3))
    forces[:, 0] = rng.normal(size=len(times))
    scenario = types.SimpleNamespace(load_t=jnp.asarray(times))
    term = diffrax.ODETerm(lambda t, y, args: external.load_force(t, times, forces)[0])

    @eqx.filter_jit
    def solve(controller):
        return diffrax.diffeqsolve(term, diffrax.Tsit5(), 0.0, 0.1, 1e-3, jnp.asarray(0.0), max_steps=2000,
                                   stepsize_controller=controller, saveat=diffrax.SaveAt(steps=True))

    exact = np.trapezoid(forces[:, 0], times)
    on = solve(Options().controller(scenario))
    off = solve(Options(load_breakpoints=False).controller())
    ends_on, ends_off = (np.asarray(x.ts)[np.isfinite(x.ts)] for x in (on, off))
    assert np.isin(times[1:-1], ends_on).all()
    assert not np.isin(times[1:-1], ends_off).all()
    err_on, err_off = (abs(float(np.asarray(x.ys)[np.isfinite(x.ts)][-1]) - exact) for x in (on, off))
    print(f"|y(t1) - exact|: {err_on:.1e} with breakpoints, {err_off:.1e} without")
    assert err_on < 1e-15 and err_off > 1e3 * err_on


def test_energy_is_conserved_for_an_undamped_passive_chain(model):
    undamped = eqx.tree_at(lambda m: m.bushings.damping, model, jnp.zeros_like(model.bushings.damping))
    spec = {"model": {"muscles": "none", "ligaments": False, "bushings": True},
            "initial": {"pitch2": 0.3, "aux3jnt_r3": -0.1, "yaw1": 0.2, "aux1jnt_r3": 0.15, "roll2": 0.1,
                        "pitch2_speed": 2.0, "aux1jnt_r3_speed": -3.0, "aux5jnt_r1_speed": 1.0},
            "t_end": 0.3, "output_dt": 0.01}
    sc, opt, _ = build_scenario(undamped, spec)
    traj = simulate(undamped, sc, dataclasses.replace(opt, rtol=1e-12, atol=1e-14, solver="dopri8"))
    assert int(traj.result) == 0

    def energy(q, u):
        return D.kinetic_energy(undamped, q, u) + F.potential_energy(undamped, q, bushings=True)

    E, KE = jax.jit(jax.vmap(lambda q, u: (energy(q, u), D.kinetic_energy(undamped, q, u))))(traj.q, traj.u)
    drift = np.abs(np.asarray(E - E[0])).max()
    print(f"energy drift {drift:.2e} J; |E0| {abs(float(E[0])):.3f} J; max KE {float(KE.max()):.3f} J")
    assert drift / abs(float(E[0])) < 1e-8
    assert drift / float(KE.max()) < 1e-8  # also relative to the energy that is exchanged
    assert float(KE.max() - KE.min()) > 0.1 * float(KE.max())


def test_vmap_equals_loop(model):
    base = json.loads((DATA / "twin" / "rigid_posterior.json").read_text())
    specs = []
    for k, peak in enumerate((-30.0, -50.0, 40.0)):
        s = json.loads(json.dumps(base))
        s["model"]["ligaments"] = True
        s["t_end"] = 0.06  # the load's first 30 ms
        s["load"]["force"] = [[f[0] / -60.0 * peak, 0.0, f[0] / -60.0 * peak * (k == 2)] for f in s["load"]["force"]]
        s["scale"] = {"m_rate": 0.5 + 0.25 * k}
        specs.append(s)
    built = [build_scenario(model, s) for s in specs]
    models = [scale_model(model, b[2]) for b in built]
    # Batched and single runs round differently, so adaptive steps may differ at round-off: the
    # two agree to the solver's tolerance, which is made tight here.
    opt = dataclasses.replace(built[0][1], rtol=1e-10, atol=1e-12)
    batch = simulate_batch(stack(models), stack([b[0] for b in built]), opt, model_batched=True)
    for k, (sc, _, _) in enumerate(built):
        one = simulate(models[k], sc, opt)
        assert int(batch.result[k]) == 0 and int(one.result) == 0
        np.testing.assert_allclose(batch.q[k], one.q, rtol=0, atol=1e-8)  # ~100 x rtol over 60 ms
        assert not np.allclose(batch.q[k], batch.q[(k + 1) % 3])  # the runs differ


KEYS = ("m_rate", "E_lin:AF", "F0:SCM", "E_toe:CL")  # ligament and muscle factors (log-scaled)


def _impact_60ms(model, muscles, rtol):
    """A 60 ms posterior impact with ligaments, the load cut at 60 ms, outputs every 2 ms;
    a step budget near its needs: diffrax's checkpointed adjoint keeps a buffer of max_steps states
    (checkpoints = max_steps), written step by step."""
    spec = json.loads((DATA / "twin" / f"{muscles}_posterior.json").read_text())
    spec["model"]["ligaments"] = True
    spec["t_end"], spec["output_dt"] = 0.06, 0.002
    n = sum(t <= 0.06 for t in spec["load"]["t"])
    spec["load"]["t"], spec["load"]["force"] = spec["load"]["t"][:n], spec["load"]["force"][:n]
    sc, opt, _ = build_scenario(model, spec)
    return sc, dataclasses.replace(opt, rtol=rtol, atol=rtol / 100, max_steps=4000)


def _impact_loss(model, sc, opt):
    """loss(log factors, initial angles, load samples, activations) of a run: the sum of squares of
    its angles and fibre lengths."""
    def f(log_f, q0, force, activation):
        s = eqx.tree_at(lambda s: (s.q0, s.load_force, s.activation), sc, (q0, force, activation))
        tr = simulate(scale_model(model, dict(zip(KEYS, jnp.exp(log_f)))), s, opt)
        return jnp.sum(tr.q ** 2) + jnp.sum(tr.fiber ** 2)
    return f


_GRADIENTS = {}


def impact_gradient(model, muscles, adjoint):
    """d loss / d (factors, initial angles, load samples, activations) at rtol 1e-10, once per
    module: the finite-difference test and the adjoint comparison use the same replay program."""
    key = (id(model), muscles, adjoint)
    if key not in _GRADIENTS:
        sc, opt = _impact_60ms(model, muscles, 1e-10)
        f = _impact_loss(model, sc, dataclasses.replace(opt, adjoint=adjoint))
        x = (jnp.zeros(len(KEYS)), sc.q0, sc.load_force, sc.activation)
        _GRADIENTS[key] = x, jax.device_get(jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))(*x))
    return _GRADIENTS[key]


def test_trajectory_gradients_equal_finite_differences(model):
    """d loss / d log(factor) for ligament and muscle parameters through an impact (the first 30 ms
    of the load, 60 ms in all), the default (replay) adjoint, along one direction that moves every
    factor (two solves). The solver's noise in the differences is ~rtol / h: 1e-7 at rtol 1e-10.
    The slow tier checks each factor apart over 100 ms at rtol 1e-11."""
    sc, opt = _impact_60ms(model, "rigid", 1e-10)
    loss = jax.jit(_impact_loss(model, sc, opt))
    x, grads = impact_gradient(model, "rigid", "replay")
    g = np.asarray(grads[0])
    assert np.all(np.abs(g) > 0), g  # every factor moves the loss
    # h = 1e-3: truncation ~h^2 ~ 1e-6 relative; smaller h meets the adaptive solver's noise
    # (~rtol / h) and kinks of the exact ligament law.
    h = 1e-3
    v = jnp.array([0.5, -0.4, 0.6, 0.45]) / np.linalg.norm([0.5, -0.4, 0.6, 0.45])
    fd = float(loss(x[0] + h * v, *x[1:]) - loss(x[0] - h * v, *x[1:])) / (2 * h)
    print("directional derivative: reverse mode", g @ v, "differences", fd)
    np.testing.assert_allclose(g @ v, fd, rtol=1e-5)


def _loss_fn(model, sc, opt, target, keys):
    def loss(log_f):
        m = scale_model(model, dict(zip(keys, jnp.exp(log_f))))
        tr = simulate(m, sc, opt)
        return jnp.sum((tr.q - target) ** 2)
    return loss


@pytest.mark.slow
def test_trajectory_gradients_per_factor_equal_finite_differences(model):
    """d loss / d log(factor) for ligament and muscle parameters through 70 ms of the load (100 ms),
    factor by factor (eight solves), at rtol 1e-11 (the differences' noise ~1e-8)."""
    spec = json.loads((DATA / "twin" / "rigid_posterior.json").read_text())
    spec["model"]["ligaments"] = True
    spec["t_end"], spec["output_dt"] = 0.1, 0.005
    sc, opt, _ = build_scenario(model, spec)
    opt = dataclasses.replace(opt, rtol=1e-11, atol=1e-13)
    target = simulate(scale_model(model, {"m_rate": 0.7, "E_lin:AF": 1.2, "F0:SCM": 0.9}), sc, opt).q
    loss = jax.jit(_loss_fn(model, sc, opt, target, KEYS))
    x0 = jnp.zeros(len(KEYS))
    g = np.asarray(jax.jit(jax.grad(loss))(x0))  # one program (eager, the pullback of a jit is two)
    assert np.all(np.abs(g) > 0), g
    h = 1e-3
    fd = np.array([(loss(x0.at[i].set(h)) - loss(x0.at[i].set(-h))) / (2 * h) for i in range(len(KEYS))])
    print("grad", g, "fd", fd)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


@pytest.mark.parametrize("muscles", ["rigid", pytest.param("compliant", marks=pytest.mark.slow)])
def test_replayed_steps_give_the_checkpointed_gradient(model, muscles):
    """The default adjoint (``neckjax.simulate.replay``: the accepted steps pulled back one by one) against
    diffrax's RecursiveCheckpointAdjoint: d loss / d (ligament and muscle factors, initial angles,
    load samples, activations) through a 60 ms impact with ligaments, float64, rtol 1e-10, within
    1e-10 relative to the largest component (both are the derivative of the same discrete solution;
    measured: a few 1e-15). Compliant tendons also carry the fibre state and its equilibrium
    initial value."""
    _, replay = impact_gradient(model, muscles, "replay")
    _, checkpoint = impact_gradient(model, muscles, "checkpoint")
    for gc, gr in zip(checkpoint, replay):
        gc, gr = np.asarray(gc), np.asarray(gr)
        assert np.abs(gc).max() > 0
        print(np.abs(gr - gc).max() / np.abs(gc).max())
        np.testing.assert_allclose(gr, gc, rtol=0, atol=1e-10 * np.abs(gc).max())


def test_replay_refuses_gradients_with_respect_to_output_times(model):
    spec = json.loads((DATA / "twin" / "rigid_posterior.json").read_text())
    spec["t_end"], spec["output_dt"] = 0.035, 0.005
    n = sum(t <= 0.035 for t in spec["load"]["t"])
    spec["load"]["t"], spec["load"]["force"] = spec["load"]["t"][:n], spec["load"]["force"][:n]
    sc, opt, _ = build_scenario(model, spec)
    with pytest.raises(ValueError, match="output times"):
        jax.grad(lambda ts: simulate(model, eqx.tree_at(lambda s: s.ts, sc, ts), opt).q.sum())(sc.ts)
