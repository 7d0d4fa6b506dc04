"""Write tests/data/twin/<case>.npz: OpenSim 4.6 trajectories of the scenarios in tests/data/twin/.

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_trajectory_reference.py [CASE ...]
Each scenario is integrated by the OpenSim twin (RungeKuttaMerson, accuracy 1e-9) and its
coordinates and speeds are saved at the scenario's output times (1 kHz). A scenario with
rate-dependent ligaments (``ExpressionBasedPointToPointForce`` elements in the twin) is run a
second time with quasi-static ones (``q_quasi_static``), so that a test can see that the case
exercises the rate law.
"""

import json
import sys
from pathlib import Path

import numpy as np

from neckjax.opensim import twin

DIR = Path(__file__).resolve().parent.parent / "data" / "twin"


def main(cases):
    for path in sorted(DIR.glob("*.json")):
        if cases and path.stem not in cases:
            continue
        spec = json.loads(path.read_text())
        ts, q, u, wall = twin.simulate_twin(spec, accuracy=1e-9)
        m, _ = twin.build_twin()
        extra = {}
        opts = spec.get("model", {})
        if opts.get("ligaments", True) and opts.get("ligament_rate", True):
            qs = dict(spec, model=dict(opts, ligament_rate=False))
            extra["q_quasi_static"] = twin.simulate_twin(qs, accuracy=1e-9)[1]
        np.savez_compressed(path.with_suffix(".npz"), ts=ts, q=q, u=u, coordinates=np.array(twin.free_coordinates(m)),
                            wall_s=wall, accuracy=1e-9, opensim_version=np.array(twin.opensim_module().GetVersion()), **extra)
        print(f"{path.stem}: {wall:.1f} s in OpenSim")


if __name__ == "__main__":
    main(sys.argv[1:])
