"""Write tests/data/torso/<case>.npz: OpenSim 4.6 trajectories of the twin with its ground joint's
six coordinates prescribed (a sled-like torso motion) or free (``"model": {"torso": "free"}``),
for the scenarios tests/data/torso/*.json. The 20 neck coordinates come first, then the six of
the ground joint (spine_tx spine_ty spine_tz gndpitch gndroll gndyaw).

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_torso_reference.py [CASE ...]
The torso motion of each scenario is one segment of linear accelerations (see
``neckjax.opensim.twin.prescribe_torso``); RungeKuttaMerson at accuracy 1e-9, output at 1 kHz.
"""

import json
import sys
from pathlib import Path

import numpy as np

from neckjax.dynamics.torso import TORSO_COORDINATES
from neckjax.opensim import twin

DIR = Path(__file__).resolve().parent.parent / "data" / "torso"


def main(cases):
    for path in sorted(DIR.glob("*.json")):
        if cases and path.stem not in cases:
            continue
        spec = json.loads(path.read_text())
        m, _ = twin.build_twin()
        names = twin.free_coordinates(m) + list(TORSO_COORDINATES)
        ts, q, u, wall = twin.simulate_twin(spec, accuracy=1e-9, coordinate_names=names)
        np.savez_compressed(path.with_suffix(".npz"), ts=ts, q=q, u=u, coordinates=np.array(names),
                            wall_s=wall, accuracy=1e-9, opensim_version=np.array(twin.opensim_module().GetVersion()))
        print(f"{path.stem}: {wall:.1f} s in OpenSim")


if __name__ == "__main__":
    main(sys.argv[1:])
