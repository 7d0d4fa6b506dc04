"""SI convention and the named conversion constants.

Everything inside neckjax is SI (m, kg, s, N, rad). Tables name their unit in the column
(``rest_length_mm``, ``area_mm2``, ``E_lin_MPa``, ``I_AP_kgcm2``) and are converted here, once,
when they are read (:mod:`neckjax.params.tables`).
"""

MM = 1e-3  # m per mm
MM2 = 1e-6  # m^2 per mm^2
MPA = 1e6  # Pa per MPa
KG_CM2 = 1e-4  # kg m^2 per kg cm^2
MM_PER_S = 1e-3  # (m/s) per (mm/s)
DEG = 3.141592653589793 / 180.0  # rad per degree

GRAVITY = 9.80665  # m/s^2, standard gravity (the .osim's value), along -y
