"""OpenSim force elements of the model's ligaments, shared by the twin and the export."""

from __future__ import annotations

import math


def ligament_curve(osim, toe_strain: float, E_toe: float, E_lin: float):
    """Eq. 3 as a function of l / l0 over pcsa_force = A E_lin: 0 below 1, slope E_toe / E_lin up to
    1 + toe_strain, slope 1 beyond (points to l / l0 = 10, extrapolated linearly past it)."""
    f = osim.PiecewiseLinearFunction()
    y_toe = E_toe * toe_strain / E_lin
    f.addPoint(0.0, 0.0)
    f.addPoint(1.0, 0.0)
    f.addPoint(1.0 + toe_strain, y_toe)
    f.addPoint(10.0, y_toe + (10.0 - 1.0 - toe_strain))
    return f


def rate_ligament_expression(rest_length: float, area: float, toe_strain: float, E_toe: float, E_lin: float,
                             m_rate: float, log_base: float = math.e) -> str:
    """Eq. 1-4 as the expression of an OpenSim ``ExpressionBasedPointToPointForce`` (tension > 0)
    in its variables ``d`` (length, m) and ``ddot`` (lengthening speed, m/s): the exact law of
    :func:`neckjax.forces.ligament.ligament_force`, kinks included."""
    from ..forces.ligament import QUASI_STATIC_RATE

    def c(x):  # a constant in full precision, in parentheses (Lepton reads 1e-05 and unary minus)
        return f"({float(x)!r})"

    eps = f"(d/{c(rest_length)}-1)"
    f_l = f"{c(area)}*({c(E_toe)}*max({eps},0)+{c(E_lin - E_toe)}*max({eps}-{c(toe_strain)},0))"
    v0 = c(QUASI_STATIC_RATE)
    f_v = f"(1+{c(m_rate / math.log(log_base))}*log(max(ddot,{v0})/{v0}))"
    return f"{f_l}*{f_v}"


def ligament_element(osim, bodies, name, body1, p1, body2, p2, rest_length, area, toe_strain, E_toe, E_lin,
                     m_rate=0.0, rate: bool = False, log_base: float = math.e):
    """One ligament element between ``p1`` on ``body1`` and ``p2`` on ``body2`` (SI): an OpenSim
    ``Ligament`` with the quasi-static law (eq. 2-3, :func:`ligament_curve`), or (``rate``) an
    ``ExpressionBasedPointToPointForce`` with eq. 1-4 (:func:`rate_ligament_expression`)."""
    if rate:
        f = osim.ExpressionBasedPointToPointForce()
        f.setName(name)
        f.setBody1Name(body1)
        f.setBody2Name(body2)
        f.setPoint1(osim.Vec3(*map(float, p1)))
        f.setPoint2(osim.Vec3(*map(float, p2)))
        f.setExpression(rate_ligament_expression(rest_length, area, toe_strain, E_toe, E_lin, m_rate, log_base))
        return f
    lig = osim.Ligament()
    lig.setName(name)
    lig.set_resting_length(float(rest_length))
    lig.set_pcsa_force(float(area * E_lin))
    lig.set_force_length_curve(ligament_curve(osim, float(toe_strain), float(E_toe), float(E_lin)))
    path = lig.updGeometryPath()
    path.appendNewPathPoint(f"{name}_1", bodies.get(body1), osim.Vec3(*map(float, p1)))
    path.appendNewPathPoint(f"{name}_2", bodies.get(body2), osim.Vec3(*map(float, p2)))
    return lig

