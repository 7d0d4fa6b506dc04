"""Write ``tests/data/opensim_muscle_reference.npz``: OpenSim 4.6 ``DeGrooteFregly2016Muscle``
values that ``tests/test_muscle.py`` checks ``neckjax.forces.muscle`` against.

Needs the opensim extra (``pip install opensim==4.6``); run from anywhere:

    python tests/opensim/make_muscle_reference.py

Contents
--------
(a) curves, from the muscle's own methods on grids of normalised values:
    ``calcActiveForceLengthMultiplier`` (width scale 1 and 1.5), ``calcPassiveForceMultiplier``
    (strain 0.7 and 0.6), ``calcForceVelocityMultiplier``, ``calcForceVelocityInverseCurve``,
    ``calcTendonForceMultiplier`` / ``...Derivative`` / ``calcTendonForceLengthInverseCurve``
    (strain 0.049 and 0.033);
(b) muscle level: a one-body model on a slider joint, one DeGrooteFregly2016Muscle from the
    ground origin to the body origin (so the path length is the slider coordinate and the
    lengthening speed its speed), parameters of six muscles of the .osim, passive strain 0.7 and
    tendon strain 0.049 as ``replaceMuscles`` sets them, vmax 10 l_opt/s; activation is the
    activation state (its dynamics play no role at a fixed state); rigid tendon
    (``ignore_tendon_compliance``) and compliant tendon (explicit mode, state
    ``normalized_tendon_force``); fibre damping 0, 0.01 and 0.1 (0.1 is what ``replaceMuscles``
    copies from the .osim's Millard muscles). Each state is realized to Acceleration and the
    tendon force, active/passive fibre force along the tendon, fibre length and velocity,
    pennation angle, d fT/dt are recorded, and for the compliant tendon also the fT that
    ``Model.equilibrateMuscles`` finds at the same path length, speed and activation (NaN where
    OpenSim throws because the residual has the same sign at fT = 0 and 5).
    It also records what ``replaceMuscles`` gives the muscles of the .osim (the packaged source
    model).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import opensim as osim

from neckjax.params.resources import DEFAULT_OSIM

OUT = Path(__file__).resolve().parents[1] / "data" / "opensim_muscle_reference.npz"
OSIM = DEFAULT_OSIM

# name: (max_isometric_force N, optimal_fiber_length m, tendon_slack_length m,
#        pennation_angle_at_optimal rad), as in the .osim.
MUSCLES = {
    "stern_mast": (186.165, 0.108, 0.056123, 0.261799387799),
    "digastric_post": (109.62, 0.0205, 0.034134, 0.2496),
    "trap_cl": (108.64, 0.084, 0.119222, 0.523598775598),
    "trap_acr": (527.73, 0.092, 0.076582, 0.0),
    "scalenus_ant": (138.915, 0.042, 0.053421, 0.174532925199),
    "long_col_c1thx": (32.319, 0.08913, 0.087519, 0.0872664626),
}
VMAX = 10.0
PASSIVE_STRAIN = 0.7
TENDON_STRAIN = 0.049
DAMPINGS = (0.0, 0.01, 0.1)
N_STATES = 20  # per muscle, tendon model and damping: 6 * 2 * 3 * 20 = 720 states


def curve_muscle(passive_strain=PASSIVE_STRAIN, tendon_strain=TENDON_STRAIN, width=1.0):
    m = osim.DeGrooteFregly2016Muscle()
    m.set_passive_fiber_strain_at_one_norm_force(passive_strain)
    m.set_tendon_strain_at_one_norm_force(tendon_strain)
    m.set_active_force_width_scale(width)
    m.finalizeFromProperties()
    return m


def curves():
    D = osim.DeGrooteFregly2016Muscle
    out = {}
    lM = np.concatenate([np.linspace(0.2, 1.8, 161), [0.15, 0.18, 1.9, 2.0]])
    out["curve_lM_norm"] = lM
    for w in (1.0, 1.5):
        m = curve_muscle(width=w)
        out[f"curve_fL_w{w:g}"] = np.array([m.calcActiveForceLengthMultiplier(x) for x in lM])
    for e0 in (0.7, 0.6):
        m = curve_muscle(passive_strain=e0)
        out[f"curve_fPE_e{e0:g}"] = np.array([m.calcPassiveForceMultiplier(x) for x in lM])
    v = np.linspace(-1.1, 1.1, 221)
    out["curve_vM_norm"] = v
    out["curve_fV"] = np.array([D.calcForceVelocityMultiplier(x) for x in v])
    f = np.linspace(0.0, 1.79, 180)
    out["curve_fV_grid"] = f
    out["curve_fV_inverse"] = np.array([D.calcForceVelocityInverseCurve(x) for x in f])
    lT = np.linspace(0.9, 1.08, 181)
    out["curve_lT_norm"] = lT
    fT = np.linspace(-0.15, 5.0, 207)
    out["curve_fT_grid"] = fT
    for eT in (0.049, 0.033):
        m = curve_muscle(tendon_strain=eT)
        out[f"curve_fT_e{eT:g}"] = np.array([m.calcTendonForceMultiplier(x) for x in lT])
        out[f"curve_dfT_e{eT:g}"] = np.array(
            [m.calcTendonForceMultiplierDerivative(x) for x in lT]
        )
        out[f"curve_fT_inverse_e{eT:g}"] = np.array(
            [m.calcTendonForceLengthInverseCurve(x) for x in fT]
        )
    return out


def slider_model(params, rigid, damping):
    F0, lopt, lts, alpha0 = params
    model = osim.Model()
    body = osim.Body("body", 1.0, osim.Vec3(0), osim.Inertia(1e-3))
    model.addBody(body)
    joint = osim.SliderJoint("slider", model.getGround(), body)
    model.addJoint(joint)
    mus = osim.DeGrooteFregly2016Muscle()
    mus.setName("muscle")
    mus.set_max_isometric_force(F0)
    mus.set_optimal_fiber_length(lopt)
    mus.set_tendon_slack_length(lts)
    mus.set_pennation_angle_at_optimal(alpha0)
    mus.set_max_contraction_velocity(VMAX)
    mus.set_passive_fiber_strain_at_one_norm_force(PASSIVE_STRAIN)
    mus.set_tendon_strain_at_one_norm_force(TENDON_STRAIN)
    mus.set_fiber_damping(damping)
    mus.set_ignore_activation_dynamics(False)
    mus.set_ignore_tendon_compliance(rigid)
    mus.set_tendon_compliance_dynamics_mode("explicit")
    mus.addNewPathPoint("origin", model.getGround(), osim.Vec3(0))
    mus.addNewPathPoint("insertion", body, osim.Vec3(0))
    model.addForce(mus)
    state = model.initSystem()
    return model, joint.getCoordinate(), osim.DeGrooteFregly2016Muscle.safeDownCast(
        model.getMuscles().get(0)
    ), state


def muscle_level(rng):
    cols = {k: [] for k in (
        "muscle", "F0", "l_opt", "l_ts", "alpha0", "vmax", "fiber_damping", "rigid",
        "lMT", "vMT", "activation", "fT", "tendon_force", "active_along", "passive_along",
        "passive_elastic_along", "fiber_length", "fiber_velocity", "pennation_angle",
        "dfT_dt", "fT_equilibrium",
    )}
    for im, (name, params) in enumerate(MUSCLES.items()):
        F0, lopt, lts, alpha0 = params
        w = lopt * np.sin(alpha0)
        curves_m = curve_muscle()
        for rigid in (True, False):
            for beta in DAMPINGS:
                model, coord, mus, s0 = slider_model(params, rigid, beta)
                for _ in range(N_STATES):
                    lM = lopt * rng.uniform(0.5, 1.6)
                    a = float(np.exp(rng.uniform(np.log(0.01), 0.0)))
                    vMT = rng.uniform(-0.5, 0.5)
                    lM_along = np.sqrt(lM**2 - w**2)
                    if rigid:
                        fT = np.nan
                        lMT = lts + lM_along
                    else:
                        # A tendon force whose inverted force-velocity multiplier lies inside
                        # the curve's range: fibre force at a random vM_norm in [-0.8, 0.8].
                        cos_a = lM_along / lM
                        vn = rng.uniform(-0.8, 0.8)
                        fT = cos_a * (
                            a * curves_m.calcActiveForceLengthMultiplier(lM / lopt)
                            * osim.DeGrooteFregly2016Muscle.calcForceVelocityMultiplier(vn)
                            + curves_m.calcPassiveForceMultiplier(lM / lopt)
                        )
                        lMT = lts * curves_m.calcTendonForceLengthInverseCurve(fT) + lM_along
                    s = osim.State(s0)
                    coord.setValue(s, lMT)
                    coord.setSpeedValue(s, vMT)
                    mus.setActivation(s, a)
                    if not rigid:
                        mus.setNormalizedTendonForce(s, fT)
                    model.realizeAcceleration(s)
                    assert abs(mus.getLength(s) - lMT) < 1e-15 * max(1.0, lMT)
                    assert abs(mus.getLengtheningSpeed(s) - vMT) < 1e-15
                    assert mus.getActivation(s) == a
                    cols["muscle"].append(im)
                    cols["F0"].append(F0)
                    cols["l_opt"].append(lopt)
                    cols["l_ts"].append(lts)
                    cols["alpha0"].append(alpha0)
                    cols["vmax"].append(VMAX)
                    cols["fiber_damping"].append(beta)
                    cols["rigid"].append(rigid)
                    cols["lMT"].append(lMT)
                    cols["vMT"].append(vMT)
                    cols["activation"].append(a)
                    cols["fT"].append(fT)
                    cols["tendon_force"].append(mus.getTendonForce(s))
                    cols["active_along"].append(mus.getActiveFiberForceAlongTendon(s))
                    cols["passive_along"].append(mus.getPassiveFiberForceAlongTendon(s))
                    cols["passive_elastic_along"].append(
                        mus.getPassiveFiberElasticForceAlongTendon(s)
                    )
                    cols["fiber_length"].append(mus.getFiberLength(s))
                    cols["fiber_velocity"].append(mus.getFiberVelocity(s))
                    cols["pennation_angle"].append(mus.getPennationAngle(s))
                    if rigid:
                        cols["dfT_dt"].append(np.nan)
                        cols["fT_equilibrium"].append(np.nan)
                    else:
                        cols["dfT_dt"].append(mus.getNormalizedTendonForceDerivative(s))
                        se = osim.State(s)
                        try:
                            model.equilibrateMuscles(se)
                            cols["fT_equilibrium"].append(mus.getNormalizedTendonForce(se))
                        except RuntimeError as err:  # no sign change of the residual on [0, 5]
                            if "same sign" not in str(err):
                                raise
                            cols["fT_equilibrium"].append(np.nan)
    out = {f"state_{k}": np.asarray(v) for k, v in cols.items()}
    out["muscle_names"] = np.array(list(MUSCLES))
    return out


def replaced_properties():
    """What replaceMuscles gives the .osim's muscles (empty if the model is not beside us)."""
    if not OSIM.exists():
        return {}
    model = osim.Model(str(OSIM))
    osim.DeGrooteFregly2016Muscle.replaceMuscles(model)
    ms = [osim.DeGrooteFregly2016Muscle.safeDownCast(model.getMuscles().get(i))
          for i in range(model.getMuscles().getSize())]
    return {
        "replaced_passive_strain": np.array([m.get_passive_fiber_strain_at_one_norm_force()
                                             for m in ms]),
        "replaced_tendon_strain": np.array([m.get_tendon_strain_at_one_norm_force() for m in ms]),
        "replaced_vmax": np.array([m.get_max_contraction_velocity() for m in ms]),
        "replaced_fiber_damping": np.array([m.get_fiber_damping() for m in ms]),
        "replaced_width_scale": np.array([m.get_active_force_width_scale() for m in ms]),
        "replaced_ignore_tendon_compliance": np.array([m.get_ignore_tendon_compliance()
                                                       for m in ms]),
    }


def main() -> int:
    osim.Logger.setLevelString("Warn")
    rng = np.random.default_rng(20160)
    data = {"opensim_version": np.array(osim.__version__)}
    data.update(curves())
    data.update(muscle_level(rng))
    data.update(replaced_properties())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(OUT, **data)
    print(f"wrote {OUT.name}: {OUT.stat().st_size / 1024:.0f} kB, "
          f"{data['state_lMT'].size} muscle states")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
