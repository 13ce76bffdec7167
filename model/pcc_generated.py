"""PCC soft joint dynamics and tip kinematics: GENERATED, DO NOT EDIT.

Written by ``python -m model.derive_pcc`` from the RPPR DH table (thesis table 3.1);
edit model/derive_pcc.py and regenerate. The derivation and its comparison with the
thesis's appendix B are in that script's docstring.

Each function switches to a Taylor series below its Q_SERIES threshold, where the
closed form's L/q terms would lose precision.
"""

import math as _m

Q_SERIES = {'inertia_shape': 1.0, 'inertia_shape_dq': 1.0, 'inertia_shape_dq2': 1.0, 'potential_shape': 0.5, 'gravity_shape': 0.5, 'gravity_shape_dq': 0.5, 'tip_x_shape': 0.5, 'tip_y_shape': 0.5, 'tip_x_shape_dq': 0.5, 'tip_y_shape_dq': 0.5, 'tip_x_shape_dq2': 0.5, 'tip_y_shape_dq2': 0.5}


def inertia_shape(q):
    """M(q) = Izz/4 + m L^2 inertia_shape(q) [1]."""
    if -1.0 < q < 1.0:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(q**2*((1/256094948229120000)*q**2 - 1/753220435968000) + 1/2789705318400) - 1/13412044800) + 1/87091200) - 1/806400) + 1/11520) - 1/288) + 1/16
    return (1/4)*(q**2 - 2*q*_m.sin(q) - 2*_m.cos(q) + 2)/q**4


def inertia_shape_dq(q):
    """d inertia_shape / dq [1/rad]."""
    if -1.0 < q < 1.0:
        return q*(q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(1/16005934264320000 - 1/5947093797765120000*q**2) - 1/53801459712000) + 1/232475443200) - 1/1341204480) + 1/10886400) - 1/134400) + 1/2880) - 1/144)
    return (1/2)*(-q**2*_m.cos(q) - q**2 + 4*q*_m.sin(q) + 4*_m.cos(q) - 4)/q**5


def inertia_shape_dq2(q):
    """d^2 inertia_shape / dq^2 [1/rad^2]."""
    if -1.0 < q < 1.0:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(1/1067062284288000 - 1/349829046927360000*q**2) - 1/4138573824000) + 1/21134131200) - 1/149022720) + 1/1555200) - 1/26880) + 1/960) - 1/144
    return (1/2)*(q**3*_m.sin(q) + 7*q**2*_m.cos(q) + 3*q**2 - 20*q*_m.sin(q) - 20*_m.cos(q) + 20)/q**6


def potential_shape(q):
    """V(q) = m g L potential_shape(q) [1], the gravity potential energy."""
    if -0.5 < q < 0.5:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(1/12454041600 - 1/2615348736000*q**2) - 1/79833600) + 1/725760) - 1/10080) + 1/240) - 1/12) + 1/2
    return (1/2)*_m.sin(q)/q


def gravity_shape(q):
    """G(q) = m g L gravity_shape(q) [1], the gravity torque of the upright joint."""
    if -0.5 < q < 0.5:
        return q*(q**2*(q**2*(q**2*(q**2*(q**2*(1/1037836800 - 1/186810624000*q**2) - 1/7983360) + 1/90720) - 1/1680) + 1/60) - 1/6)
    return (1/2)*(q*_m.cos(q) - _m.sin(q))/q**2


def gravity_shape_dq(q):
    """d gravity_shape / dq [1/rad]."""
    if -0.5 < q < 0.5:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*((1/2964061900800)*q**2 - 1/14370048000) + 1/94348800) - 1/887040) + 1/12960) - 1/336) + 1/20) - 1/6
    return (-1/2*q**2*_m.sin(q) - q*_m.cos(q) + _m.sin(q))/q**3


def tip_x_shape(q):
    """tip x = L tip_x_shape(q) in the base frame [1]."""
    if -0.5 < q < 0.5:
        return q*(q**2*(q**2*(q**2*(q**2*(q**2*((1/87178291200)*q**2 - 1/479001600) + 1/3628800) - 1/40320) + 1/720) - 1/24) + 1/2)
    return 2*_m.sin((1/2)*q)**2/q


def tip_y_shape(q):
    """tip y = L tip_y_shape(q) in the base frame [1] (the robot points along -y)."""
    if -0.5 < q < 0.5:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*((1/1307674368000)*q**2 - 1/6227020800) + 1/39916800) - 1/362880) + 1/5040) - 1/120) + 1/6) - 1
    return -_m.sin(q)/q


def tip_x_shape_dq(q):
    """d tip_x_shape / dq [1/rad]."""
    if -0.5 < q < 0.5:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(1/6706022400 - 1/1394852659200*q**2) - 1/43545600) + 1/403200) - 1/5760) + 1/144) - 1/8) + 1/2
    return (q*_m.sin(q) + _m.cos(q) - 1)/q**2


def tip_y_shape_dq(q):
    """d tip_y_shape / dq [1/rad]."""
    if -0.5 < q < 0.5:
        return q*(q**2*(q**2*(q**2*(q**2*(q**2*((1/93405312000)*q**2 - 1/518918400) + 1/3991680) - 1/45360) + 1/840) - 1/30) + 1/3)
    return (-q*_m.cos(q) + _m.sin(q))/q**2


def tip_x_shape_dq2(q):
    """d^2 tip_x_shape / dq^2 [1/rad^2]."""
    if -0.5 < q < 0.5:
        return q*(q**2*(q**2*(q**2*(q**2*(q**2*(q**2*((1/23538138624000)*q**2 - 1/99632332800) + 1/558835200) - 1/4354560) + 1/50400) - 1/960) + 1/36) - 1/4)
    return (q**2*_m.cos(q) - 2*q*_m.sin(q) - 2*_m.cos(q) + 2)/q**3


def tip_y_shape_dq2(q):
    """d^2 tip_y_shape / dq^2 [1/rad^2]."""
    if -0.5 < q < 0.5:
        return q**2*(q**2*(q**2*(q**2*(q**2*(q**2*(1/7185024000 - 1/1482030950400*q**2) - 1/47174400) + 1/443520) - 1/6480) + 1/168) - 1/10) + 1/3
    return (q**2*_m.sin(q) + 2*q*_m.cos(q) - 2*_m.sin(q))/q**3


def joint_terms(q):
    """(inertia_shape, inertia_shape_dq, inertia_shape_dq2, gravity_shape, gravity_shape_dq) at q, computed together."""
    if -0.5 < q < 0.5:
        q2 = q * q
        return (q2*(q2*(q2*(q2*(q2*((1/2789705318400)*q2 - 1/13412044800) + 1/87091200) - 1/806400) + 1/11520) - 1/288) + 1/16, q*(q2*(q2*(q2*(q2*(q2*(1/232475443200 - 1/53801459712000*q2) - 1/1341204480) + 1/10886400) - 1/134400) + 1/2880) - 1/144), q2*(q2*(q2*(q2*(q2*(1/21134131200 - 1/4138573824000*q2) - 1/149022720) + 1/1555200) - 1/26880) + 1/960) - 1/144, q*(q2*(q2*(q2*(q2*(q2*(1/1037836800 - 1/186810624000*q2) - 1/7983360) + 1/90720) - 1/1680) + 1/60) - 1/6), q2*(q2*(q2*(q2*(q2*(q2*((1/2964061900800)*q2 - 1/14370048000) + 1/94348800) - 1/887040) + 1/12960) - 1/336) + 1/20) - 1/6)
    x0 = q**2
    x1 = _m.cos(q)
    x2 = _m.sin(q)
    x3 = q*x2
    x4 = x0*x1
    x5 = q**3
    x6 = q*x1 - x2
    return ((1/4)*(x0 - 2*x1 - 2*x3 + 2)/q**4, -1/2*(x0 - 4*x1 - 4*x3 + x4 + 4)/q**5, (1/2)*(3*x0 - 20*x1 + x2*x5 - 20*x3 + 7*x4 + 20)/q**6, (1/2)*x6/x0, -((1/2)*x0*x2 + x6)/x5)


def dynamics_terms(q):
    """(inertia_shape, inertia_shape_dq, gravity_shape) at q, computed together."""
    if -0.5 < q < 0.5:
        q2 = q * q
        return (q2*(q2*(q2*(q2*(q2*((1/2789705318400)*q2 - 1/13412044800) + 1/87091200) - 1/806400) + 1/11520) - 1/288) + 1/16, q*(q2*(q2*(q2*(q2*(q2*(1/232475443200 - 1/53801459712000*q2) - 1/1341204480) + 1/10886400) - 1/134400) + 1/2880) - 1/144), q*(q2*(q2*(q2*(q2*(q2*(1/1037836800 - 1/186810624000*q2) - 1/7983360) + 1/90720) - 1/1680) + 1/60) - 1/6))
    x0 = q**2
    x1 = _m.cos(q)
    x2 = _m.sin(q)
    x3 = q*x2
    return ((1/4)*(x0 - 2*x1 - 2*x3 + 2)/q**4, -1/2*(x0*x1 + x0 - 4*x1 - 4*x3 + 4)/q**5, (1/2)*(q*x1 - x2)/x0)
