"""Write tests/data/opensim_kinematics.npz: OpenSim 4.6 kinematics of the 20-DOF twin.

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_kinematics_reference.py
300 random poses, coordinates uniform in +-0.25 (coordinate units), speeds uniform in +-3 /s.
"""

from pathlib import Path

import numpy as np

from neckjax.opensim import twin

OUT = Path(__file__).resolve().parent.parent / "data" / "opensim_kinematics.npz"
N_POSES = 300


def main():
    m, s = twin.build_twin()
    names = twin.free_coordinates(m)
    bodies = ["spine", "cerv7", "cerv6", "cerv5", "cerv4", "cerv3", "cerv2", "cerv1", "skull"]
    muscles = [m.getMuscles().get(i).getName() for i in range(m.getMuscles().getSize())]
    rng = np.random.default_rng(20261213)
    q = rng.uniform(-0.25, 0.25, (N_POSES, len(names)))
    u = rng.uniform(-3.0, 3.0, (N_POSES, len(names)))
    R = np.zeros((N_POSES, len(bodies), 3, 3))
    p = np.zeros((N_POSES, len(bodies), 3))
    com = np.zeros((N_POSES, 3))
    L = np.zeros((N_POSES, len(muscles)))
    V = np.zeros_like(L)
    skull = m.getBodySet().get("skull")
    for i in range(N_POSES):
        twin.set_state(m, s, names, q[i], u[i])
        for k, b in enumerate(bodies):
            R[i, k], p[i, k] = twin.transform(m.getBodySet().get(b), s)
        com[i] = twin.vec3(skull.findStationLocationInGround(s, skull.getMassCenter()))
        for k, n in enumerate(muscles):
            mu = m.getMuscles().get(n)
            L[i, k] = mu.getLength(s)
            V[i, k] = mu.getLengtheningSpeed(s)
    np.savez_compressed(OUT, coordinates=np.array(names), bodies=np.array(bodies), muscles=np.array(muscles),
                        q=q, u=u, R=R, p=p, skull_com=com, muscle_length=L, muscle_speed=V,
                        opensim_version=np.array(twin.opensim_module().GetVersion()))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} kB)")


if __name__ == "__main__":
    main()
