"""Sled-test torso input (neckjax.dynamics.torso): the sled pulse form, axes and units, the readings that are
refused; the NBDL data's own conventions and their mapping to the model (data/nbdl-15g-frontal)."""

import numpy as np
import pandas as pd
import pytest
from conftest import REPO

from neckjax.dynamics.torso import AXES, build_torso_motion
from neckjax.study.validate import COLUMNS, G0, lowpass, read_subject, torso_spec

NBDL = REPO / "data" / "nbdl-15g-frontal" / "subjects"
SUBJECTS = sorted(NBDL.glob("PID*.csv"))
T1C7 = [-0.0475, 0.3613, 0.0]

T = [0.0, 0.01, 0.02, 0.04]
DISP = [[0.0, 0.0, 0.0], [0.004, 0.001, -0.002], [0.012, 0.002, -0.001], [0.02, 0.0, 0.003]]  # m
SLED = [[0.0, 0.0, 0.0], [-100.0, 0.0, 0.0], [-150.0, 0.0, 0.0], [-20.0, 0.0, 0.0]]  # m/s^2


def _knots(m):
    return np.asarray(m.x), np.asarray(m.v), np.asarray(m.a)


def test_sled_pulse_plus_relative_displacement_equals_inertial_acceleration():
    """torso = sled + displacement on the sled: the same knots as the inertial acceleration
    (sled pulse + the displacement's spline second derivative) from the same initial rate."""
    from scipy.interpolate import CubicSpline

    sled = build_torso_motion({"t": T, "sled_acceleration": SLED, "displacement": DISP})
    s = CubicSpline(T, DISP, axis=0, bc_type="natural")
    inertial = build_torso_motion({"t": T, "acceleration": (np.asarray(SLED) + s(T, 2)).tolist(),
                                   "velocity": s(T[0], 1).tolist()})
    x, v, a = _knots(sled)
    xi, vi, ai = _knots(inertial)
    assert np.abs(a[:, :3] - ai[:, :3]).max() < 1e-9
    assert np.abs(v[:, :3] - vi[:, :3]).max() < 1e-12
    # the sled's own translation is kept: position on the sled = the given displacement
    rel = x[:, :3] - np.asarray(sled.sled)[:, 0]
    assert np.abs(rel - np.asarray(DISP)).max() < 1e-15
    assert np.abs(x[:, :3] - xi[:, :3] - np.asarray(DISP)[0]).max() < 1e-12


def test_axes_and_units_of_a_sled_test():
    """Rows in the NBDL axes (X forward, Y left, Z up) and units (ms, mm, deg, g) = the same motion
    in the model's axes and SI: x = X, y = Z, z = -Y; a rotation about Y (flexion) is -gndpitch."""
    P = AXES["x-forward-y-left-z-up"]
    assert np.array_equal(P @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])
    disp_mm = [[1.0, 2.0, 3.0], [4.0, -1.0, 2.0], [0.0, 1.0, 1.0], [2.0, 2.0, 2.0]]
    rot_deg = [[0.0, 0.0, 0.0], [0.0, 5.0, 0.0], [1.0, 12.0, -2.0], [0.0, 20.0, 0.0]]
    sled_g = [[0.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [-15.0, 0.0, 0.0], [-2.0, 0.0, 0.0]]
    nbdl = build_torso_motion({"t": [t * 1e3 for t in T], "axes": "x-forward-y-left-z-up",
                               "units": {"time": "ms", "length": "mm", "angle": "deg", "acceleration": "g"},
                               "displacement": disp_mm, "rotation": rot_deg, "sled_acceleration": sled_g})
    d = np.asarray(disp_mm) * 1e-3
    r = np.radians(rot_deg)
    si = build_torso_motion({"t": T, "displacement": np.stack([d[:, 0], d[:, 2], -d[:, 1]], 1).tolist(),
                             # (gndpitch, gndroll, gndyaw) about z, x, y = (-rot Y, rot X, rot Z)
                             "rotation": np.stack([-r[:, 1], r[:, 0], r[:, 2]], 1).tolist(),
                             "sled_acceleration": (np.asarray(sled_g) * G0).tolist()})
    for a, b in zip(_knots(nbdl), _knots(si)):
        assert np.abs(a - b).max() < 1e-12
    assert np.asarray(nbdl.t)[-1] == pytest.approx(0.04, abs=1e-15)
    # SAE J211 (X forward, Y right, Z down): a rotation about Y is +gndpitch (extension)
    sae = build_torso_motion({"t": T, "axes": "sae-j211", "rotation": [[0.0, 0.1, 0.0]] * 4})
    assert np.allclose(np.asarray(sae.x)[:, 3:], [[0.1, 0.0, 0.0]] * 4)


@pytest.mark.parametrize("spec, message", [
    ({"sled_acceleration": SLED, "acceleration": SLED}, "not both"),
    ({"sled_acceleration": SLED, "displacement": (np.asarray(DISP) * 1e3).tolist()}, "wrong units"),  # mm as m
    ({"rotation": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [20.0, 0.0, 0.0]]}, "degrees read as radians"),
    ({"acceleration": (np.asarray(SLED) * 1e3).tolist()}, "wrong units"),  # mm/s^2
    ({"acceleration": SLED, "axes": "z-up"}, "torso.axes"),
    ({"acceleration": SLED, "units": {"length": "cm"}}, "torso.units.length"),
    ({"acceleration": SLED, "point": [-47.5, 361.3, 0.0]}, "metres"),
    ({"displacement": DISP, "velocity": [1.0, 0.0, 0.0]}, "goes with"),
])
def test_wrong_readings_are_errors(spec, message):
    with pytest.raises(ValueError, match=message):
        build_torso_motion({"t": T, **spec})


# --- the NBDL data: conventions, checked on the data ---------------------------------------------

def test_nbdl_conventions_in_the_data():
    """Z up, Y rotation = flexion, accelerations inertial in sled axes, displacements on the sled."""
    assert len(SUBJECTS) == 4
    for f in SUBJECTS:
        d = pd.read_csv(f)
        t = d.time_ms.to_numpy() * 1e-3
        dt = t[1] - t[0]
        # Z up: at peak head rotation (flexion, > 75 deg) the head has dropped by > 150 mm
        k = int(np.argmax(d.head_y_rot_deg))
        assert d.head_y_rot_deg[k] > 75 and d.head_z_disp_mm[k] < -150, f.name
        # T1 Z acceleration = d^2/dt^2 of T1 Z displacement (the sled does not move in Z): both
        # low-passed alike (100 Hz; the displacements are held steps), the velocities agree to
        # 0.05 m/s and the accelerations to 1.7 g (of 30-80 g peaks; measured 0.7-0.9 g)
        z = lowpass(d.t1_z_disp_mm * 1e-3, dt, 100.0)
        az = lowpass(d.t1_z_acc_g * G0, dt, 100.0)
        vz = np.gradient(z, dt)
        v_int = np.concatenate([[0.0], np.cumsum((az[1:] + az[:-1]) / 2 * dt)])
        assert np.abs(v_int - vz)[20:-20].max() < 0.05, f.name
        assert np.abs(np.gradient(vz, dt) - az)[20:-20].max() < 1.7 * G0, f.name
        # X: acceleration minus d^2/dt^2 of the displacement on the sled is the sled pulse, a
        # deceleration along X (forward) of about 15 g, delta-v about 17 m/s
        x = lowpass(d.t1_x_disp_mm * 1e-3, dt, 100.0)
        sled = lowpass(d.t1_x_acc_g * G0, dt, 100.0) - np.gradient(np.gradient(x, dt), dt)
        assert -17 * G0 < sled.min() < -14 * G0, f.name
        assert -18.0 < np.sum(sled) * dt < -16.0, f.name
        # the head's angular acceleration is the second derivative of its rotation (rad): least-squares
        # factor 0.73 (PID1635, r = 0.83) to 1.00 (r = 1.00) after the same 100 Hz low-pass
        r = lowpass(np.radians(d.head_y_rot_deg), dt, 100.0)
        ar = lowpass(d.head_y_rot_acc_rad_s2, dt, 100.0)
        d2 = np.gradient(np.gradient(r, dt), dt)
        k = (ar @ d2) / (d2 @ d2)
        print(f.name, f"angular acceleration = {k:.3f} x d2(rotation) (r = {np.corrcoef(ar, d2)[0, 1]:.3f})")
        assert 0.7 < k < 1.1 and np.corrcoef(ar, d2)[0, 1] > 0.8, f.name


def test_nbdl_drive_in_model_axes():
    """validate's drive: the torso's inertial acceleration at the T1-C7 joint centre is the (low-passed)
    T1 acceleration, X -> model x and Z -> model y; its position on the sled is the T1 displacement;
    its pitch is minus the T1 Y rotation (a T1 flexion is a rotation about -z)."""
    f = SUBJECTS[0]
    vals = read_subject(f)
    m = build_torso_motion(torso_spec(vals, T1C7, 100.0))
    t = vals.time_ms.to_numpy() * 1e-3
    dt = t[1] - t[0]
    a = np.asarray(m.a)
    assert np.abs(a[:, 0] - lowpass(vals.t1_x_acc_g * G0, dt, 100.0)).max() < 1e-9
    assert np.abs(a[:, 1] - lowpass(vals.t1_z_acc_g * G0, dt, 100.0)).max() < 1e-9
    assert np.abs(a[:, 2]).max() == 0
    rel = np.asarray(m.x)[:, :3] - np.asarray(m.sled)[:, 0]
    assert np.abs(rel[:, 0] - lowpass(vals.t1_x_disp_mm * 1e-3, dt, 100.0)).max() < 1e-12
    assert np.abs(rel[:, 1] - lowpass(vals.t1_z_disp_mm * 1e-3, dt, 100.0)).max() < 1e-12
    pitch = np.asarray(m.x)[:, 3]
    assert np.abs(pitch + np.radians(lowpass(vals.t1_y_rot_deg, dt, 100.0))).max() < 1e-12
    assert pitch.min() < np.radians(-15)  # T1 flexes forward by 15-30 deg


def _bad(tmp_path, edit):
    d = pd.read_csv(SUBJECTS[0])
    d = edit(d)
    p = tmp_path / "bad.csv"
    d.to_csv(p, index=False)
    return p


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.drop(columns=["t1_y_rot_deg"]), "missing column"),
    (lambda d: d.assign(time_ms=d.time_ms * 1e-3), "seconds"),
    (lambda d: d.assign(time_ms=d.time_ms + np.where(np.arange(len(d)) == 7, 0.2, 0.0)), "not uniformly sampled"),
    (lambda d: d.drop(index=[3]), "not uniformly sampled"),
    (lambda d: d.assign(head_y_rot_deg=np.radians(d.head_y_rot_deg)), "head_y_rot_acc_rad_s2 is .* other units"),
    (lambda d: d.assign(t1_z_disp_mm=d.t1_z_disp_mm * 1e-3), "t1_z_acc_g is .* other units"),
    (lambda d: d.assign(t1_z_acc_g=d.t1_z_acc_g * G0), "t1_z_acc_g is .* other units"),
    (lambda d: d.assign(head_x_acc_g=d.head_x_acc_g.astype(object).where(d.index != 5, "n/a")), "not a finite"),
])
def test_validate_refuses_bad_input(tmp_path, edit, message):
    with pytest.raises(ValueError, match=message):
        read_subject(_bad(tmp_path, edit))


def test_validate_reads_the_data():
    for f in SUBJECTS:
        v = read_subject(f)
        assert list(v.columns) == list(COLUMNS) and len(v) == 599
