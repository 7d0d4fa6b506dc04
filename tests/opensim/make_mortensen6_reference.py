"""Write tests/data/mortensen6/<case>.npz: OpenSim 4.6 trajectories of the unmodified .osim (its
18 coordinate couplers kept, no coordinate locked but the ground joint's; Table S1 inertias
substituted, coordinate clamping off), for the scenarios tests/data/mortensen6/*.json.

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_mortensen6_reference.py [CASE ...]
The scenarios' ``initial`` names independent coordinates; the coupled ones start at their
coupler's value. RungeKuttaMerson at accuracy 1e-9; all 24 rotation coordinates are saved.
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from neckjax.model.coupled import load_coupled_model  # noqa: E402
from neckjax.opensim import twin  # noqa: E402

DIR = Path(__file__).resolve().parent.parent / "data" / "mortensen6"


def main(cases):
    cm = load_coupled_model()
    full = cm.model.topology.coordinate_names
    P = np.asarray(cm.P)
    for path in sorted(DIR.glob("*.json")):
        if cases and path.stem not in cases:
            continue
        spec = json.loads(path.read_text())
        q = np.array([spec.get("initial", {}).get(n, 0.0) for n in cm.independent])
        u = np.array([spec.get("initial", {}).get(f"{n}_speed", 0.0) for n in cm.independent])
        run = dict(spec, initial={**{n: float(v) for n, v in zip(full, P @ q)},
                                  **{f"{n}_speed": float(v) for n, v in zip(full, P @ u)}})
        ts, qf, uf, wall = twin.simulate_twin(run, accuracy=1e-9, coordinate_names=list(full),
                                              keep_couplers=True, locked=())
        np.savez_compressed(path.with_suffix(".npz"), ts=ts, q=qf, u=uf, coordinates=np.array(full),
                            wall_s=wall, accuracy=1e-9, opensim_version=np.array(twin.opensim_module().GetVersion()))
        print(f"{path.stem}: {wall:.1f} s in OpenSim")


if __name__ == "__main__":
    main(sys.argv[1:])
