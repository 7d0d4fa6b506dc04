"""Read an exported .osim in OpenSim 4.6 and save what it computes (used by tests/test_export_osim.py,
which runs it in its own process so that OpenSim shares no memory with the test session).

    python tests/opensim/read_exported.py MODEL.osim POSES.npy OUT.npz [SCENARIO.json]

OUT.npz: ``log`` (OpenSim's warnings while reading and initialising the model), ``coordinates``
(the unlocked ones), ``masses`` (bodies in neckjax's order), ``ligament_length`` and
``muscle_length`` at the poses (rows of POSES.npy, neckjax coordinate order), ``muscle_params``
(F0, l_opt, l_ts, pennation, v_max, passive strain, tendon strain, rigid tendon, no activation
dynamics) and, with SCENARIO.json, the trajectory ``ts``, ``q`` of the scenario (its "scale" is
ignored: it is in the file) at accuracy 1e-9.
"""

import json
import sys

import numpy as np
import opensim as osim

import neckjax
from neckjax.opensim import twin


def main(model_path, poses_path, out_path, scenario_path=None):
    t = neckjax.load_model().topology
    osim.Logger.setLevelString("warn")
    sink = osim.StringLogSink()
    osim.Logger.addSink(sink)
    m = osim.Model(model_path)
    s = m.initSystem()
    log = sink.getString()
    osim.Logger.setLevelString("error")
    fs, ms = m.getForceSet(), m.getMuscles()
    L, M = [], []
    for q in np.load(poses_path):
        twin.set_state(m, s, t.coordinate_names, q)
        L.append([osim.Ligament.safeDownCast(fs.get(n)).getLength(s) for n in t.ligament_names])
        M.append([ms.get(n).getLength(s) for n in t.muscle_names])
    params = []
    for n in t.muscle_names:
        mu = osim.DeGrooteFregly2016Muscle.safeDownCast(ms.get(n))
        params.append([mu.get_max_isometric_force(), mu.get_optimal_fiber_length(), mu.get_tendon_slack_length(),
                       mu.get_pennation_angle_at_optimal(), mu.get_max_contraction_velocity(),
                       mu.get_passive_fiber_strain_at_one_norm_force(), mu.get_tendon_strain_at_one_norm_force(),
                       float(mu.get_ignore_tendon_compliance()), float(mu.get_ignore_activation_dynamics())])
    out = dict(log=np.array(log), coordinates=np.array(twin.free_coordinates(m)),
               masses=np.array([m.getBodySet().get(b).getMass() for b in t.body_names]),
               ligament_length=np.array(L), muscle_length=np.array(M), muscle_params=np.array(params))
    if scenario_path:
        spec = {k: v for k, v in json.loads(open(scenario_path).read()).items() if k != "scale"}
        ts, q, _, _ = twin.simulate_twin(spec, osim_path=model_path, exported=True,
                                         coordinate_names=list(t.coordinate_names))
        out.update(ts=ts, q=q)
    np.savez(out_path, **out)


if __name__ == "__main__":
    main(*sys.argv[1:])
