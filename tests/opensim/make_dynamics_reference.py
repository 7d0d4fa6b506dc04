"""Write tests/data/opensim_dynamics.npz: OpenSim 4.6 mass matrices, bias and bushing forces.

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_dynamics_reference.py
48 random states of the 20-DOF twin (Table S1 inertias), |q| <= 0.25, |u| <= 3:
  M          mass matrix on the free coordinates (SimbodyMatterSubsystem.calcM)
  C          Coriolis/centrifugal generalized forces (inverse dynamics, udot = 0, no gravity, no forces)
  G          gravity's applied generalized forces (ID without gravity minus ID with it)
  bushing    the 8 BushingForces' applied generalized forces (same difference)
"""

from pathlib import Path

import numpy as np
import opensim as osim

from neckjax.opensim import twin

OUT = Path(__file__).resolve().parent.parent / "data" / "opensim_dynamics.npz"
N = 48


def make(gravity: bool, bushings: bool):
    m, s = twin.build_twin()
    fs = m.getForceSet()
    for i in range(fs.getSize()):
        f = fs.get(i)
        f.set_appliesForce(bushings and f.getConcreteClassName() == "BushingForce")
    if not gravity:
        m.setGravity(osim.Vec3(0, 0, 0))
    s = m.initSystem()
    return m, s


def u_indices(m, s, names):
    cset = m.getCoordinateSet()
    idx = []
    for n in names:
        for i in range(cset.getSize()):
            cset.get(i).setSpeedValue(s, 0.0)
        cset.get(n).setSpeedValue(s, 1.0)
        U = s.getU()
        idx.append(int(np.argmax([U.get(i) for i in range(U.size())])))
    return idx


def inverse_dynamics(m, s, names, q, u, idx):
    twin.set_state(m, s, names, q, u)
    m.realizeAcceleration(s)
    udot = osim.Vector(s.getNU(), 0.0)
    tau = osim.InverseDynamicsSolver(m).solve(s, udot)
    return np.array([tau.get(i) for i in idx])


def main():
    plain, s0 = make(gravity=False, bushings=False)
    grav, s1 = make(gravity=True, bushings=False)
    bush, s2 = make(gravity=False, bushings=True)
    names = twin.free_coordinates(plain)
    idx = u_indices(plain, s0, names)
    rng = np.random.default_rng(7)
    q = rng.uniform(-0.25, 0.25, (N, len(names)))
    u = rng.uniform(-3.0, 3.0, (N, len(names)))
    M = np.zeros((N, len(names), len(names)))
    C, G, B = (np.zeros((N, len(names))) for _ in range(3))
    for k in range(N):
        twin.set_state(plain, s0, names, q[k], u[k])
        plain.realizeDynamics(s0)
        Mo = osim.Matrix()
        plain.getMatterSubsystem().calcM(s0, Mo)
        M[k] = np.array([[Mo.get(i, j) for j in idx] for i in idx])
        C[k] = inverse_dynamics(plain, s0, names, q[k], u[k], idx)
        G[k] = C[k] - inverse_dynamics(grav, s1, names, q[k], u[k], idx)
        B[k] = C[k] - inverse_dynamics(bush, s2, names, q[k], u[k], idx)
    np.savez_compressed(OUT, coordinates=np.array(names), q=q, u=u, M=M, C=C, G=G, bushing=B,
                        opensim_version=np.array(osim.GetVersion()))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} kB)")


if __name__ == "__main__":
    main()
