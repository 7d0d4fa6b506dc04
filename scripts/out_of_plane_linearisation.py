"""Why free (3-D) study runs leave their plane: the linearised dynamics at each condition's initial state.

    python scripts/out_of_plane_linearisation.py [--subject SYN01] [--cohort DIR]

For one subject of a cohort, every study condition is built as the study builds it, but with every
coordinate free, and the vector field is linearised by forward-mode differentiation at the run's
initial state (neutral posture, at rest, load zero): A = d(u, qdd)/d(q, u). The out-of-plane block
(the coordinates a planar run locks) gives the eigenvalues and growth rates; the coupling block
(out-of-plane accelerations per unit in-plane displacement) and the out-of-plane acceleration at the
initial state measure the model's left/right asymmetry. For the fastest-growing mode the
contribution of every element to its stiffness, v.(d tau_e/dq) v / v.M v (which sums to lambda^2 for
a symmetric stiffness), says which muscles drive it. Prints markdown (docs/planar-runs.md).
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from neckjax.dynamics import rigid_body as dynamics
from neckjax.model.build import load_model
from neckjax.params.cohort_io import Cohort, default_cohort_dir, read_cohort
from neckjax.simulate import ode as S
from neckjax.study import cohort as C
from neckjax.study import runs as St


@eqx.filter_jit
def linearise(model, scenario, options):
    n = model.topology.n_dof
    t0 = jnp.asarray(0.0, scenario.q0.dtype)

    def f(x):
        y = S.State(q=x[:n], u=x[n:], fiber=jnp.zeros((0,), x.dtype))
        d = S.vector_field(t0, y, (model, scenario, options))
        return jnp.concatenate([d.q, d.u])

    x0 = jnp.concatenate([scenario.q0, scenario.u0])
    return jax.jacfwd(f)(x0), f(x0)


@eqx.filter_jit
def parts_stiffness(model, scenario, options, v):
    """v . d tau_e / dq . v for every muscle, every ligament and gravity (the load is zero)."""
    top = model.topology
    t0 = jnp.asarray(0.0, scenario.q0.dtype)

    def tau(q, sm, sl, sg):
        kin = S.element_kinematics(model, scenario, options, q, jnp.zeros_like(q))
        fo = S.element_forces(model, options, scenario, t0, kin, jnp.zeros((0,), q.dtype))
        fo = eqx.tree_at(lambda x: (x.muscle.total, x.ligament, x.gravity, x.external), fo,
                         (fo.muscle.total * sm, fo.ligament * sl, fo.gravity * sg, fo.external * 0.0))
        return jnp.einsum("bsk,bs->k", kin.J, S.body_wrenches(model, options, kin, fo))

    def second(sm, sl, sg):
        return jax.jvp(lambda q: jnp.dot(v, tau(q, sm, sl, sg)), (scenario.q0,), (v,))[1]

    ones = lambda k: jnp.ones(k, scenario.q0.dtype)  # noqa: E731
    g = jax.grad(second, argnums=(0, 1, 2))(ones(len(top.muscle_names)), ones(len(top.ligament_names)),
                                            jnp.asarray(1.0, scenario.q0.dtype))
    return g


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--subject", default="SYN01")
    p.add_argument("--cohort", default=None)
    a = p.parse_args()
    base = load_model()
    coh = read_cohort(a.cohort or default_cohort_dir())
    sub = coh.subjects[coh.subjects["subject"] == a.subject].reset_index(drop=True)
    coh1 = Cohort(subjects=sub, forces=coh.forces, kinematics=coh.kinematics, metadata=coh.metadata, path=coh.path)
    runs, models, _ = St.build_runs(base, coh1, log=lambda *x: None, planar=False)
    scs = St.scenarios(base, runs)
    opts = S.Options(muscles="rigid")
    top = base.topology
    names = list(top.coordinate_names)
    n = top.n_dof
    print(f"Subject {a.subject} ({'SYNTHETIC ' if coh.metadata.get('synthetic') else ''}cohort), rigid tendons, "
          "every coordinate free, linearised at the initial state (neutral posture, at rest, no load).\n")
    print("| condition | out-of-plane coordinates | unstable eigenvalues (1/s) | e-folding time (ms) | growth by 300 ms "
          "| coupling in->out / in->in | out-of-plane qdd at t=0 (rad/s^2) | asymmetry drift at 300 ms (rad) "
          "| atol seed grown by 300 ms (rad) | drivers of the fastest mode (share of lambda^2) |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for k, run in enumerate(runs):
        m, sc = models[k], jax.tree.map(lambda x, k=k: x[k], scs)
        A, f0 = (np.asarray(x) for x in linearise(m, sc, opts))
        inp = np.array([c in C.PLANE_COORDINATES[run.direction] for c in names])
        out_idx = np.flatnonzero(~inp)
        in_idx = np.flatnonzero(inp)
        so = np.concatenate([out_idx, n + out_idx])
        lam, vec = np.linalg.eig(A[np.ix_(so, so)])
        unstable = lam[lam.real > 1e-9]
        top_i = int(np.argmax(lam.real))
        sigma = float(lam[top_i].real)
        vq = np.zeros(n)
        vq[out_idx] = np.real(vec[: len(out_idx), top_i])
        vq /= np.linalg.norm(vq)
        # coupling: out-of-plane accelerations per unit in-plane displacement, against the in-plane block
        c_oi = np.linalg.norm(A[np.ix_(n + out_idx, in_idx)])
        c_ii = np.linalg.norm(A[np.ix_(n + in_idx, in_idx)])
        Mq = np.asarray(dynamics.mass_matrix(m, sc.q0))
        sm, sl, sg = (np.asarray(x) for x in parts_stiffness(m, sc, opts, jnp.asarray(vq)))
        # the drift the asymmetry at rest explains: the linear out-of-plane system from rest under
        # its initial acceleration b, after 300 ms (matrix exponential of the augmented system),
        # against the error the solver admits per step on a coordinate that is near 0 (atol)
        from scipy.linalg import expm

        Aoo = A[np.ix_(so, so)]
        k = len(so)
        aug = np.zeros((k + 1, k + 1))
        aug[:k, :k] = Aoo
        aug[:k, k] = f0[so]
        drift = np.abs((expm(aug * 0.3)[:k, k])[: len(out_idx)]).max()
        seed = opts.atol * np.exp(sigma * 0.3) if sigma > 0 else opts.atol
        vMv = float(vq @ Mq @ vq)
        contrib = {}
        for name, grp, val in zip(top.muscle_names, top.muscle_groups, sm):
            contrib[grp] = contrib.get(grp, 0.0) + val / vMv
        lig = float(np.sum(sl)) / vMv
        grav = float(sg) / vMv
        total = sum(contrib.values()) + lig + grav
        drivers = sorted(contrib.items(), key=lambda kv: -kv[1])[:3]
        dtext = ", ".join(f"{g} {v / total:+.0%}" for g, v in drivers) + f"; ligaments {lig / total:+.0%}, gravity {grav / total:+.0%}"
        modes = ", ".join(f"{z.real:.1f}" + (f"±{abs(z.imag):.1f}i" if abs(z.imag) > 1e-9 else "")
                          for z in sorted(unstable, key=lambda z: -z.real)[:4]) or "none"
        top_coord = names[int(np.argmax(np.abs(vq)))]
        print(f"| {run.condition} | {len(out_idx)} (mode mostly `{top_coord}`) | {modes} | "
              f"{1e3 / sigma if sigma > 0 else float('inf'):.0f} | {np.exp(sigma * 0.3) if sigma > 0 else 1:.1e} | "
              f"{c_oi / c_ii:.1e} | {np.abs(f0[n + out_idx]).max():.1e} | {drift:.1e} | {seed:.1e} | {dtext} "
              f"(sum {total:.0f} vs lambda^2 {sigma ** 2:.0f}) |", flush=True)


if __name__ == "__main__":
    main()
