"""Write tests/data/export/<case>.npz: a model exported by ``python -m neckjax export-osim``,
loaded and integrated by OpenSim 4.6.

Needs the opensim extra. Run from the repository root:
    python tests/opensim/make_export_reference.py
For each scenario tests/data/export/<case>.json (its "scale" is applied before the export), the
model is exported, read back by OpenSim, and OpenSim's ligament and muscle lengths at random poses
and its trajectory (RungeKuttaMerson, accuracy 1e-9, the scenario's output times) are saved.
"""

import json
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import neckjax  # noqa: E402
from neckjax.model.build import scale_model  # noqa: E402
from neckjax.opensim import twin  # noqa: E402
from neckjax.opensim.export import export_osim  # noqa: E402

DIR = Path(__file__).resolve().parent.parent / "data" / "export"
N_POSES, POSE_RANGE, SEED = 30, 0.3, 0


def opensim_lengths(path, names, ligaments, muscles, poses):
    osim = twin.opensim_module()
    m = osim.Model(str(path))
    s = m.initSystem()
    fs, ms = m.getForceSet(), m.getMuscles()
    L, M = [], []
    for q in poses:
        twin.set_state(m, s, names, q)
        L.append([osim.Ligament.safeDownCast(fs.get(n)).getLength(s) for n in ligaments])
        M.append([ms.get(n).getLength(s) for n in muscles])
    return np.array(L), np.array(M)


def main(cases):
    base = neckjax.load_model()
    t = base.topology
    poses = np.random.default_rng(SEED).uniform(-POSE_RANGE, POSE_RANGE, (N_POSES, t.n_dof))
    for path in sorted(DIR.glob("*.json")):
        if cases and path.stem not in cases:
            continue
        spec = json.loads(path.read_text())
        model = scale_model(base, spec.get("scale", {}))
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "model.osim"
            tendon = "compliant" if spec.get("model", {}).get("muscles") == "compliant" else "rigid"
            export_osim(model, out, muscles=tendon)
            lig_len, mus_len = opensim_lengths(out, t.coordinate_names, t.ligament_names, t.muscle_names, poses)
            run = {k: v for k, v in spec.items() if k != "scale"}  # the scale is in the exported file
            ts, q, u, wall = twin.simulate_twin(run, osim_path=out, exported=True,
                                                coordinate_names=list(t.coordinate_names))
        np.savez_compressed(path.with_suffix(".npz"), ts=ts, q=q, u=u, coordinates=np.array(t.coordinate_names),
                            poses=poses, ligament_length=lig_len, muscle_length=mus_len, accuracy=1e-9,
                            wall_s=wall, opensim_version=np.array(twin.opensim_module().GetVersion()))
        print(f"{path.stem}: {wall:.1f} s in OpenSim")


if __name__ == "__main__":
    main(sys.argv[1:])
