"""The true plant of an arm: N constant-curvature segments (model.chain_dynamics) driven through
each chamber's asymmetric pneumatic lag, RK4 at 1 kHz, compiled.

The equations are model.chain_dynamics's, eq 3.1 and 3.9 of the thesis generalised,

    M(q) q_ddot + C(q, q_dot) q_dot + G(q) = Q(p) - K (q - q_rest) - D q_dot,

with q = (Dx_1, Dy_1, ..., Dx_N, Dy_N) the bending components of Della Santina, Bicchi and Rus
(2020). Both compiled recursions run on the generated one-segment poses and their partial
derivatives of ``model.chain_generated``, compiled as they are (numba; ``_compiled_generated``
rebinds their one global, ``bend_coefficients``, to its compiled twin):

* ``_dynamics_terms`` (the plant's q_ddot): M, C q_dot and G as sums over the bodies of their
  Jacobian columns, the coordinates' spatial twists and the bodies' accelerations at
  q_ddot = 0 carried as 3-vectors from segment to segment (its docstring has the equations);
* ``_end_kinematics`` (the ends' kinematics for the sensors): model.chain_dynamics._terms's
  recursion itself (every end's pose, its partial derivatives and its second time derivative
  at q_ddot = 0 by the product rule) as loops over 3 x 4 [R | p] blocks, without its M and
  C q_dot + G, which are ``_dynamics_terms``'.

``tests/test_chain_sim.py`` holds the plant's q_ddot equal to ``model.chain_dynamics.dynamics``
to 1e-9 at random states (N = 1..4) and the ends' kinematics to finite differences of
``model.chain_dynamics.forward_kinematics``. M is solved by a Cholesky factorisation written
out (n <= 8).

The chambers: each one's pressure follows its regulator's set point as the exact first-order
step of ``model.chamber_lag.PneumaticLag`` (inflate tau above the pressure, deflate tau below),
segment by segment; RK4's stages see the pressure at the substep's start, middle and end, as in
``sim.plant``. Sub-steps: ``substeps_for`` divides the 1 ms step by the least whole number that
keeps h |lambda| <= sim.plant.RK4_STABLE_H_LAMBDA for the chain's fastest pole
(``fastest_pole_rps``: the compiled kernel's linearisation at rest over a set of bends).

Many samples in one compiled loop, the same floats as one call each (tests/test_chain_sim.py):
``ChainPlant.advance_through`` advances to a list of times (an open-loop world's events) and
evaluates q_ddot there; ``tip_kinematics_many`` is ``tip_kinematics`` over many states;
``tip_positions_m`` the last end's position over many q (forward_kinematics' to rounding).

``python -m sim.chain_plant`` prints the benchmark: wall seconds per simulated second and the
real-time factor for N = 1..4.
"""

from __future__ import annotations

import argparse
import math
import time
import types

import numba
import numpy as np

from model import chain_generated as gen
from model.chain_dynamics import chamber_allocation
from model.chain_parameters import ChainParameters, SegmentParameters
from model.chamber_lag import PneumaticLag
from sim.plant import RK4_STABLE_H_LAMBDA
from sim.waveforms import CommandSchedule

#: columns of the per-segment constants array (``segment_constants``)
(_LENGTH, _MASS, _W0, _W1, _W2, _STIFF, _DAMP, _REST_X, _REST_Y, _ALLOC, _INFLATE,
 _DEFLATE) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 15, 16)
N_CONSTANTS = 17
#: bends [rad] and directions [rad] of the rest states whose poles ``fastest_pole_rps`` checks
POLE_BENDS_RAD = (0.0, 0.5, 1.0, 1.5)
POLE_DIRECTIONS_RAD = (0.0, 2.0 * math.pi / 3.0)


def _compiled_generated(function: types.FunctionType) -> object:
    """A generated function of model.chain_generated compiled by numba, unchanged: its only
    global, ``bend_coefficients``, is bound to its compiled twin."""
    scope = dict(vars(gen), bend_coefficients=numba.njit(gen.bend_coefficients))
    return numba.njit(types.FunctionType(function.__code__, scope, function.__name__))


#: the tip's and the body's poses and their partial derivatives to order 2 (2 x 6 x 12 floats)
_segment_poses_d2 = _compiled_generated(gen.segment_poses_d2)
#: the tip's and the body's poses alone (2 x 12 floats)
_segment_poses = _compiled_generated(gen.segment_poses)


def _compiled_unpack(size: int) -> object:
    """A compiled ``out[k] = values[k]`` for k < size, written out: numba indexes a tuple by a
    loop variable through a copy of the whole tuple per access (10x slower)."""
    lines = [f"    out[{k}] = values[{k}]" for k in range(size)]
    scope: dict[str, object] = {}
    exec("def unpack(values, out):\n" + "\n".join(lines), scope)  # noqa: S102
    return numba.njit(inline="always")(scope["unpack"])


#: the 144 floats of gen.segment_poses_d2 (2 frames x 6 derivatives x 3 x 4) into an array
_unpack_d2 = _compiled_unpack(144)


def segment_constants(params: ChainParameters, lags: tuple[PneumaticLag, ...]) -> np.ndarray:
    """(N, N_CONSTANTS) float array the kernel reads: per segment L, m, the pseudo-inertia's
    diag(Sigma) (model.chain_dynamics._pseudo_inertia), K, D, q_rest, the 2 x 3 allocation
    alpha (g_i cos a_i; g_i sin a_i) row-major (eq 3.2-3.3 generalised) and the lag's taus."""
    if len(lags) != params.n_segments:
        raise ValueError(f"lags: expected one PneumaticLag per segment ({params.n_segments}), "
                         f"got {len(lags)}")
    allocation = chamber_allocation(params)
    out = np.zeros((params.n_segments, N_CONSTANTS))
    for j, (s, lag) in enumerate(zip(params.segments, lags, strict=True)):
        ib, ia = s.bending_inertia_kgm2, s.axial_inertia_kgm2
        out[j, :_ALLOC] = (s.length_m, s.mass_kg, 0.5 * ia, 0.5 * ia, ib - 0.5 * ia,
                           s.stiffness_nm_per_rad, s.damping_nms_per_rad, *s.rest_bend_rad)
        out[j, _ALLOC:_INFLATE] = allocation[2 * j:2 * j + 2, 3 * j:3 * j + 3].reshape(-1)
        out[j, _INFLATE], out[j, _DEFLATE] = lag.inflate_tau_s, lag.deflate_tau_s
    return out


def _work_arrays(n_segments: int) -> tuple[np.ndarray, ...]:
    """The kernel's scratch and results, for N segments (n = 2N coordinates):

    frames, frames_v, frames_a : (N + 1, 3, 4)
        Frame 0 the base (identity, still), frame j + 1 segment j's end: its [R | p], dT/dt
        and d^2T/dt^2 at q_ddot = 0 in the base frame.
    frames_d : (N + 1, n, 3, 4)
        dT/dq_a of each frame (zero for a >= 2 (j + 1): never written).
    local : (2, 6, 3, 4)
        The generated tip and body poses and their derivatives to order 2 in the segment's
        base frame (gen.DERIVATIVES' first six).
    vel and acc (2, 3, 4), mass (n, n), rhs (n,).
    twist_w, twist_v, jac_v, jac_w : (n, 3)
        ``_dynamics_terms``'s coordinates' twists and a body's Jacobian columns.
    rotations : (2, 3, 4)
        ``_dynamics_terms``'s segment base frame, twice (the next one is built in the other).
    """
    n = 2 * n_segments
    frames = np.zeros((n_segments + 1, 3, 4))
    frames[0, :, :3] = np.eye(3)
    return (frames, np.zeros((n_segments + 1, 3, 4)), np.zeros((n_segments + 1, 3, 4)),
            np.zeros((n_segments + 1, n, 3, 4)), np.zeros((2, 6, 3, 4)),
            np.zeros((2, 3, 4)), np.zeros((2, 3, 4)), np.zeros((n, n)),
            np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
            np.zeros((2, 3, 4)))


@numba.njit(cache=True, inline="always")
def _mul(a, b, b33, out):  # noqa: ANN001
    """out = a @ b for 3 x 4 blocks of 4 x 4 matrices whose last rows are (0, 0, 0, 0) for a
    and (0, 0, 0, b33) for b (b33 = 1: a pose, 0: a derivative)."""
    for i in range(3):
        for c in range(4):
            out[i, c] = a[i, 0] * b[0, c] + a[i, 1] * b[1, c] + a[i, 2] * b[2, c]
        out[i, 3] += a[i, 3] * b33


@numba.njit(cache=True, inline="always")
def _mul_add(a, b, b33, scale, out):  # noqa: ANN001
    """out += scale (a @ b), the blocks as in ``_mul``."""
    for i in range(3):
        for c in range(4):
            out[i, c] += scale * (a[i, 0] * b[0, c] + a[i, 1] * b[1, c] + a[i, 2] * b[2, c])
        out[i, 3] += scale * a[i, 3] * b33


@numba.njit(cache=True)
def _end_kinematics(q, qd, seg, work):  # noqa: ANN001
    """Every segment end's pose, velocity and acceleration at q_ddot = 0 and partial derivatives
    (work[0..3]) by the forward recursion of model.chain_dynamics._terms (its docstring has the
    equations): segment j's end is P_j H with P_j = frame j, so d_a (P H) = d_a P H + P d_a H
    and (P H)'' = P'' H + 2 P' H' + P H''. (M and C q_dot + G are ``_dynamics_terms``'.)"""
    frames, frames_v, frames_a, frames_d = work[0], work[1], work[2], work[3]
    local, vel, acc = work[4], work[5], work[6]
    local_flat = local.reshape(144)
    for j in range(seg.shape[0]):
        prefix, prefix_v, prefix_a, prefix_d = frames[j], frames_v[j], frames_a[j], frames_d[j]
        tip, tip_v, tip_a, tip_d = (frames[j + 1], frames_v[j + 1], frames_a[j + 1],
                                    frames_d[j + 1])
        v0, v1 = qd[2 * j], qd[2 * j + 1]
        _unpack_d2(_segment_poses_d2(q[2 * j], q[2 * j + 1], seg[j, _LENGTH]), local_flat)
        for i in range(3):
            for c in range(4):
                vel[0, i, c] = v0 * local[0, 1, i, c] + v1 * local[0, 2, i, c]
                acc[0, i, c] = (v0 * v0 * local[0, 3, i, c]
                                + 2.0 * v0 * v1 * local[0, 4, i, c]
                                + v1 * v1 * local[0, 5, i, c])
        for a in range(2 * j):
            _mul(prefix_d[a], local[0, 0], 1.0, tip_d[a])
        _mul(prefix, local[0, 1], 0.0, tip_d[2 * j])
        _mul(prefix, local[0, 2], 0.0, tip_d[2 * j + 1])
        _mul(prefix_a, local[0, 0], 1.0, tip_a)
        _mul_add(prefix_v, vel[0], 0.0, 2.0, tip_a)
        _mul_add(prefix, acc[0], 0.0, 1.0, tip_a)
        _mul(prefix_v, local[0, 0], 1.0, tip_v)
        _mul_add(prefix, vel[0], 0.0, 1.0, tip_v)
        _mul(prefix, local[0, 0], 1.0, tip)


@numba.njit(cache=True, inline="always")
def _cross(a, b):  # noqa: ANN001
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@numba.njit(cache=True, inline="always")
def _dot(a, b):  # noqa: ANN001
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True, inline="always")
def _add(a, b):  # noqa: ANN001
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@numba.njit(cache=True, inline="always")
def _rotate(r, v):  # noqa: ANN001
    """r[:, :3] @ v for a 3 x 4 block r."""
    return (r[0, 0] * v[0] + r[0, 1] * v[1] + r[0, 2] * v[2],
            r[1, 0] * v[0] + r[1, 1] * v[1] + r[1, 2] * v[2],
            r[2, 0] * v[0] + r[2, 1] * v[1] + r[2, 2] * v[2])


@numba.njit(cache=True, inline="always")
def _column(r, c):  # noqa: ANN001
    return (r[0, c], r[1, c], r[2, c])


@numba.njit(cache=True, inline="always")
def _angular(d, r):  # noqa: ANN001
    """vee of the antisymmetric part of d_R r_R^T (3 x 4 blocks): for d = dR the angular
    velocity (or Jacobian column) of R; for d = R'' at q_ddot = 0 its angular acceleration
    (R'' R^T = [alpha]x + [w]x^2, the square symmetric)."""
    def row_dot(i, j):  # noqa: ANN202
        return d[i, 0] * r[j, 0] + d[i, 1] * r[j, 1] + d[i, 2] * r[j, 2]
    return (0.5 * (row_dot(2, 1) - row_dot(1, 2)), 0.5 * (row_dot(0, 2) - row_dot(2, 0)),
            0.5 * (row_dot(1, 0) - row_dot(0, 1)))


@numba.njit(cache=True)
def _dynamics_terms(q, qd, seg, gravity, work):  # noqa: ANN001
    """M (work[7], symmetric) and C q_dot + G (work[8]): model.chain_dynamics._terms's
    quantities by rigid-body kinematics on 3-vectors, the plant's fast path.

    The pseudo-inertia sums of model.chain_dynamics equal, for a body with centre of mass x_b,
    rotation R_b and inertia I = diag(I_b, I_b, I_a) in its frame (I_w = R_b I R_b^T),

        M_kl  += m Jv_k . Jv_l + Jw_k . I_w Jw_l
        rhs_k += Jv_k . m (x_b''_0 - g) + Jw_k . (I_w alpha_0 + w x I_w w)

    (Jv, Jw the body's linear and angular Jacobian columns; x_b''_0, alpha_0 its accelerations
    at q_ddot = 0). Coordinate a of segment i moves everything beyond segment i's end by the
    spatial twist (w_a, v_a): d x / dq_a = w_a x x + v_a, d R / dq_a = [w_a]x R; segment i's own
    body by the generated local derivatives. Velocities and accelerations are carried from
    segment base to segment base by w = w_P + R_P w_L, alpha = alpha_P + w_P x R_P w_L +
    R_P alpha_L, x'' = p_P'' + alpha_P x r + w_P x (w_P x r) + 2 w_P x R_P l' + R_P l''.
    """
    local, vel, acc, mass, rhs = work[4], work[5], work[6], work[7], work[8]
    twist_w, twist_v, jac_v, jac_w, rotations = work[9], work[10], work[11], work[12], work[13]
    local_flat = local.reshape(144)
    n_seg = seg.shape[0]
    n = 2 * n_seg
    for k in range(n):
        rhs[k] = 0.0
        for k2 in range(n):
            mass[k, k2] = 0.0
    prefix = rotations[0]
    for i in range(3):
        for c in range(4):
            prefix[i, c] = 1.0 if i == c else 0.0
    w_p = (0.0, 0.0, 0.0)
    alpha_p = (0.0, 0.0, 0.0)
    acc_p = (0.0, 0.0, 0.0)
    g = (gravity[0], gravity[1], gravity[2])
    for j in range(n_seg):
        prefix = rotations[j % 2]
        v0, v1 = qd[2 * j], qd[2 * j + 1]
        _unpack_d2(_segment_poses_d2(q[2 * j], q[2 * j + 1], seg[j, _LENGTH]), local_flat)
        for f in range(1 if j + 1 == n_seg else 0, 2):  # the last tip is not needed
            for i in range(3):
                for c in range(4):
                    vel[f, i, c] = v0 * local[f, 1, i, c] + v1 * local[f, 2, i, c]
                    acc[f, i, c] = (v0 * v0 * local[f, 3, i, c]
                                    + 2.0 * v0 * v1 * local[f, 4, i, c]
                                    + v1 * v1 * local[f, 5, i, c])
        p_p = _column(prefix, 3)
        # -- the body (frame 1)
        frame = local[1, 0]
        w_local = _rotate(prefix, _angular(vel[1], frame))
        w_b = _add(w_p, w_local)
        alpha_b = _add(_add(alpha_p, _cross(w_p, w_local)),
                       _rotate(prefix, _angular(acc[1], frame)))
        r = _rotate(prefix, _column(frame, 3))
        rv = _rotate(prefix, _column(vel[1], 3))
        x_b = _add(p_p, r)
        a_b = _add(_add(_add(acc_p, _cross(alpha_p, r)), _cross(w_p, _cross(w_p, r))),
                   _add(_cross(w_p, (2.0 * rv[0], 2.0 * rv[1], 2.0 * rv[2])),
                        _rotate(prefix, _column(acc[1], 3))))
        z = _rotate(prefix, _column(frame, 2))
        for a in range(2 * j):
            wa = (twist_w[a, 0], twist_w[a, 1], twist_w[a, 2])
            jv = _add(_cross(wa, x_b), (twist_v[a, 0], twist_v[a, 1], twist_v[a, 2]))
            jac_w[a, 0], jac_w[a, 1], jac_w[a, 2] = wa
            jac_v[a, 0], jac_v[a, 1], jac_v[a, 2] = jv
        for own in range(2):
            a = 2 * j + own
            jw = _rotate(prefix, _angular(local[1, 1 + own], frame))
            jv = _rotate(prefix, _column(local[1, 1 + own], 3))
            jac_w[a, 0], jac_w[a, 1], jac_w[a, 2] = jw
            jac_v[a, 0], jac_v[a, 1], jac_v[a, 2] = jv
        m = seg[j, _MASS]
        ia = 2.0 * seg[j, _W0]
        ib = seg[j, _W2] + seg[j, _W0]
        # I_w v = I_b v + (I_a - I_b) z (z . v), z the body's axis
        zw = (ia - ib) * _dot(z, w_b)
        iw_w = (ib * w_b[0] + zw * z[0], ib * w_b[1] + zw * z[1], ib * w_b[2] + zw * z[2])
        za = (ia - ib) * _dot(z, alpha_b)
        torque = _add((ib * alpha_b[0] + za * z[0], ib * alpha_b[1] + za * z[1],
                       ib * alpha_b[2] + za * z[2]), _cross(w_b, iw_w))
        force = (m * (a_b[0] - g[0]), m * (a_b[1] - g[1]), m * (a_b[2] - g[2]))
        for k in range(2 * j + 2):
            jwk = (jac_w[k, 0], jac_w[k, 1], jac_w[k, 2])
            jvk = (jac_v[k, 0], jac_v[k, 1], jac_v[k, 2])
            zk = (ia - ib) * _dot(z, jwk)
            iwk = (ib * jwk[0] + zk * z[0], ib * jwk[1] + zk * z[1], ib * jwk[2] + zk * z[2])
            for k2 in range(k + 1):
                mass[k, k2] += (m * (jvk[0] * jac_v[k2, 0] + jvk[1] * jac_v[k2, 1]
                                     + jvk[2] * jac_v[k2, 2])
                                + iwk[0] * jac_w[k2, 0] + iwk[1] * jac_w[k2, 1]
                                + iwk[2] * jac_w[k2, 2])
            rhs[k] += _dot(jvk, force) + _dot(jwk, torque)
        if j + 1 == n_seg:
            break
        # -- the tip (frame 0): the next segment's base, and the twists of this one's
        frame = local[0, 0]
        w_local = _rotate(prefix, _angular(vel[0], frame))
        r = _rotate(prefix, _column(frame, 3))
        rv = _rotate(prefix, _column(vel[0], 3))
        p_t = _add(p_p, r)
        acc_p = _add(_add(_add(acc_p, _cross(alpha_p, r)), _cross(w_p, _cross(w_p, r))),
                     _add(_cross(w_p, (2.0 * rv[0], 2.0 * rv[1], 2.0 * rv[2])),
                          _rotate(prefix, _column(acc[0], 3))))
        alpha_p = _add(_add(alpha_p, _cross(w_p, w_local)),
                       _rotate(prefix, _angular(acc[0], frame)))
        w_p = _add(w_p, w_local)
        for own in range(2):
            a = 2 * j + own
            wa = _rotate(prefix, _angular(local[0, 1 + own], frame))
            dp = _rotate(prefix, _column(local[0, 1 + own], 3))
            va = _cross(wa, p_t)
            twist_w[a, 0], twist_w[a, 1], twist_w[a, 2] = wa
            twist_v[a, 0], twist_v[a, 1], twist_v[a, 2] = (dp[0] - va[0], dp[1] - va[1],
                                                           dp[2] - va[2])
        following = rotations[(j + 1) % 2]
        _mul(prefix, frame, 1.0, following)
    for k in range(n):
        for k2 in range(k + 1, n):
            mass[k, k2] = mass[k2, k]


@numba.njit(cache=True)
def _qdd(q, qd, p, seg, gravity, work, out):  # noqa: ANN001
    """out = q_ddot (eq 3.9 generalised) at (q, q_dot) under chamber pressures p (3N,) [Pa]."""
    _dynamics_terms(q, qd, seg, gravity, work)
    mass, rhs = work[7], work[8]
    n_seg = seg.shape[0]
    for j in range(n_seg):
        for a in range(2):
            k = 2 * j + a
            force = 0.0
            for i in range(3):
                force += seg[j, _ALLOC + 3 * a + i] * p[3 * j + i]
            rest = seg[j, _REST_X + a]
            out[k] = (force - rhs[k] - seg[j, _STIFF] * (q[k] - rest)
                      - seg[j, _DAMP] * qd[k])
    _solve_spd(mass, out)


@numba.njit(cache=True)
def _solve_spd(a, b):  # noqa: ANN001
    """b <- a^-1 b for a symmetric positive definite (n, n) a, by Cholesky (a overwritten)."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        d = math.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= a[i, k] * b[k]
        b[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= a[k, i] * b[k]
        b[i] = s / a[i, i]


@numba.njit(cache=True)
def _integrate(state, t_s, set_points, t0_s, dt_s, n_full, h_full, h_last, seg, gravity,
               work):  # noqa: ANN001
    """RK4 from t_s over n_full substeps of h_full [s] and one of h_last (0: none); returns the
    set-point row the last substep used.

    state : (4N + 3N,) [q (2N), q_dot (2N), p (3N)], advanced in place. set_points : (rows, 3N)
    [Pa], row k from t0_s + k dt_s (dt_s = 0: row 0 held). Each chamber takes the exact
    first-order step of model.chamber_lag toward its set point at h/2 and h (its segment's
    inflate tau above it, deflate tau below); RK4's stages 1, 2-3 and 4 see the pressure at the
    substep's start, middle and end, as sim.plant's loop does.
    """
    n_seg = seg.shape[0]
    n = 2 * n_seg
    n_p = 3 * n_seg
    q, qd, p = state[:n].copy(), state[n:2 * n].copy(), state[2 * n:].copy()
    p_mid, p_end = np.empty(n_p), np.empty(n_p)
    up, down = np.empty(n_seg), np.empty(n_seg)
    k1, k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    qs, vs, v2, v3 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    last_row = set_points.shape[0] - 1
    row = 0
    steps = n_full + (1 if h_last > 0.0 else 0)
    for step in range(steps):
        h = h_last if step == n_full else h_full
        if step == 0 or step == n_full:
            for j in range(n_seg):
                up[j] = math.exp(-0.5 * h / seg[j, _INFLATE])
                down[j] = math.exp(-0.5 * h / seg[j, _DEFLATE])
        if dt_s > 0.0:
            row = min(max(int((t_s - t0_s) / dt_s + 1e-9), 0), last_row)
        for i in range(n_p):
            c = set_points[row, i]
            f = up[i // 3] if c > p[i] else down[i // 3]
            p_mid[i] = c + (p[i] - c) * f
            p_end[i] = c + (p[i] - c) * f * f
        _qdd(q, qd, p, seg, gravity, work, k1)
        for i in range(n):
            qs[i] = q[i] + 0.5 * h * qd[i]
            vs[i] = qd[i] + 0.5 * h * k1[i]
        _qdd(qs, vs, p_mid, seg, gravity, work, k2)
        for i in range(n):
            v2[i] = vs[i]
            qs[i] = q[i] + 0.5 * h * v2[i]
            vs[i] = qd[i] + 0.5 * h * k2[i]
        _qdd(qs, vs, p_mid, seg, gravity, work, k3)
        for i in range(n):
            v3[i] = vs[i]
            qs[i] = q[i] + h * v3[i]
            vs[i] = qd[i] + h * k3[i]
        _qdd(qs, vs, p_end, seg, gravity, work, k4)
        for i in range(n):
            q[i] += h / 6.0 * (qd[i] + 2.0 * v2[i] + 2.0 * v3[i] + vs[i])
            qd[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(n_p):
            p[i] = p_end[i]
        t_s += h
    state[:n], state[n:2 * n], state[2 * n:] = q, qd, p
    return row


@numba.njit(cache=True)
def _tip_kinematics(q, qd, qdd, seg, work, out):  # noqa: ANN001
    """Every segment end's pose and its first two time derivatives at (q, q_dot, q_ddot):
    out (N, 3, 3, 4) = [T, dT/dt, d^2T/dt^2] as 3 x 4 [R | p] blocks in the base frame.
    d^2T/dt^2 = sum_a dT/dq_a q_ddot_a + (its value at q_ddot = 0)."""
    _end_kinematics(q, qd, seg, work)
    frames, frames_v, frames_a, frames_d = work[0], work[1], work[2], work[3]
    for j in range(seg.shape[0]):
        for i in range(3):
            for c in range(4):
                out[j, 0, i, c] = frames[j + 1, i, c]
                out[j, 1, i, c] = frames_v[j + 1, i, c]
                total = frames_a[j + 1, i, c]
                for a in range(2 * j + 2):
                    total += frames_d[j + 1, a, i, c] * qdd[a]
                out[j, 2, i, c] = total


@numba.njit(cache=True)
def _advance_through(state, t_s, times_s, want_qdd, set_points, t0_s, dt_s, h, seg, gravity,
                     work, states, qdds):  # noqa: ANN001
    """ChainPlant.advance to each of times_s (E,) in turn, recording the state (E, 7N) and,
    where want_qdd[e], q_ddot (E, 2N) there; the same arithmetic as advance's Python (whole
    substeps of h plus one shorter remainder, nothing below 1e-12 s). Returns (the plant's
    time after the last, the set-point row the last substep used, -1 if none ran)."""
    n = 2 * seg.shape[0]
    row = -1
    for e in range(times_s.shape[0]):
        duration = times_s[e] - t_s
        if duration > 1e-12:
            n_full = int(duration / h + 1e-9)
            h_last = duration - n_full * h
            if h_last <= 1e-12:
                h_last = 0.0
            row = _integrate(state, t_s, set_points, t0_s, dt_s, n_full, h, h_last, seg,
                             gravity, work)
            t_s += n_full * h + h_last
        states[e] = state
        if want_qdd[e]:
            _qdd(state[:n].copy(), state[n:2 * n].copy(), state[2 * n:].copy(), seg, gravity,
                 work, qdds[e])
    return t_s, row


@numba.njit(cache=True)
def _tip_kinematics_many(q, qd, qdd, seg, work, out):  # noqa: ANN001
    """out[k] = _tip_kinematics at row k of q, qd, qdd (K, 2N): out (K, N, 3, 3, 4)."""
    for k in range(q.shape[0]):
        _tip_kinematics(q[k], qd[k], qdd[k], seg, work, out[k])


def tip_kinematics_many(q_rad: np.ndarray, qd_rad_per_s: np.ndarray,
                        qdd_rad_per_s2: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """``tip_kinematics`` at many states, in one compiled loop.

    Parameters
    ----------
    q_rad, qd_rad_per_s, qdd_rad_per_s2 : (K, 2N) array_like
        The states [rad, rad/s, rad/s^2].
    seg : (N, N_CONSTANTS) ndarray
        ``segment_constants(...)``.

    Returns
    -------
    (K, N, 3, 3, 4) ndarray
        Row k: tip_kinematics(q_rad[k], qd_rad_per_s[k], qdd_rad_per_s2[k], seg), the same
        floats.
    """
    q, qd, qdd = (np.ascontiguousarray(np.asarray(a, dtype=float).reshape(-1, 2 * seg.shape[0]))
                  for a in (q_rad, qd_rad_per_s, qdd_rad_per_s2))
    out = np.zeros((q.shape[0], seg.shape[0], 3, 3, 4))
    _tip_kinematics_many(q, qd, qdd, seg, _work_arrays(seg.shape[0]), out)
    return out


@numba.njit(cache=True)
def _tip_positions(q, lengths, out):  # noqa: ANN001
    """out[k] (3,) = the last end's position at q[k] (2N,): model.chain_dynamics._poses's
    prefix products T_j = T_(j-1) H_j of the generated tip poses H_j, as 3 x 4 blocks."""
    prefix, following = np.empty((3, 4)), np.empty((3, 4))
    for k in range(q.shape[0]):
        for i in range(3):
            for c in range(4):
                prefix[i, c] = 1.0 if i == c else 0.0
        for j in range(lengths.shape[0]):
            h = _segment_poses(q[k, 2 * j], q[k, 2 * j + 1], lengths[j])  # tip: h[0..11]
            for i in range(3):
                for c in range(4):
                    following[i, c] = (prefix[i, 0] * h[c] + prefix[i, 1] * h[4 + c]
                                       + prefix[i, 2] * h[8 + c])
                following[i, 3] += prefix[i, 3]
            prefix[:, :] = following
        for i in range(3):
            out[k, i] = prefix[i, 3]


def tip_positions_m(q_rad: np.ndarray, params: ChainParameters) -> np.ndarray:
    """The last segment end's position at many states, compiled.

    Parameters
    ----------
    q_rad : (K, 2N) array_like
        Bending components [rad].
    params : ChainParameters

    Returns
    -------
    (K, 3) ndarray
        Row k: model.chain_dynamics.forward_kinematics(q_rad[k], params)[-1][1] [m], to
        rounding (numpy's 4 x 4 products sum in their own order: within 1e-15 m for arms of
        a metre).
    """
    q = np.ascontiguousarray(q_rad, dtype=float)
    if q.ndim != 2 or q.shape[1] != params.n_coordinates:
        raise ValueError(f"q_rad: expected shape (K, {params.n_coordinates}), got {q.shape}")
    out = np.empty((q.shape[0], 3))
    _tip_positions(q, np.array([s.length_m for s in params.segments]), out)
    return out


#: the relative step of ``_linearisation``'s central differences (their error ~ step^2)
POLE_DIFFERENCE_STEP = 1e-6


@numba.njit(cache=True)
def _linearisation(q, qd, p, seg, gravity, work, step):  # noqa: ANN001
    """The (4N, 4N) state matrix [[0, I], [d q_ddot/dq, d q_ddot/dq_dot]] of ``_qdd`` at
    (q, q_dot) under chamber pressures p, by central differences of step (max(1, |x|) step)."""
    n = q.shape[0]
    a = np.zeros((2 * n, 2 * n))
    plus, minus = np.empty(n), np.empty(n)
    for c in range(2 * n):
        x = np.concatenate((q, qd))
        h = step * max(1.0, abs(x[c]))
        x[c] += h
        _qdd(x[:n].copy(), x[n:].copy(), p.copy(), seg, gravity, work, plus)
        x[c] -= 2.0 * h
        _qdd(x[:n].copy(), x[n:].copy(), p.copy(), seg, gravity, work, minus)
        for r in range(n):
            a[n + r, c] = (plus[r] - minus[r]) / (2.0 * h)
    for r in range(n):
        a[r, n + r] = 1.0
    return a


def fastest_pole_rps(params: ChainParameters) -> float:
    """The largest |lambda| [1/s] of the chain's linearisation at rest (q_dot = 0, no
    pressure) with every segment bent by POLE_BENDS_RAD toward POLE_DIRECTIONS_RAD (the
    straight pose included): the compiled kernel's Jacobian by central differences
    (``_linearisation``), model.chain_dynamics.linearise's to 1e-6 relative
    (tests/test_chain_sim.py), at a fraction of its cost."""
    n = params.n_segments
    seg = segment_constants(params, (PneumaticLag(),) * n)
    gravity = np.asarray(params.gravity_mps2, dtype=float)
    work = _work_arrays(n)
    fastest = 0.0
    for bend in POLE_BENDS_RAD:
        for direction in POLE_DIRECTIONS_RAD if bend > 0.0 else (0.0,):
            q = np.tile([bend * math.cos(direction), bend * math.sin(direction)], n)
            a = _linearisation(q, np.zeros(2 * n), np.zeros(3 * n), seg, gravity, work,
                               POLE_DIFFERENCE_STEP)
            fastest = max(fastest, float(np.max(np.abs(np.linalg.eigvals(a)))))
    return fastest


def substeps_for(params: ChainParameters, substep_s: float) -> int:
    """RK4 steps per ``substep_s`` [s] keeping h |lambda| <= RK4_STABLE_H_LAMBDA for the chain's
    fastest pole (sim.plant.substeps_for's rule; 1 unless a segment is stiff or light)."""
    return max(1, math.ceil(substep_s * fastest_pole_rps(params) / RK4_STABLE_H_LAMBDA))


class ChainPlant:
    """The simulated arm's true state, advanced in fixed substeps.

    Parameters
    ----------
    params : ChainParameters
        The true chain.
    lags : tuple of PneumaticLag
        Each segment's chambers (one per segment).
    substep_s : float
        Largest RK4 step [s], at most 1 ms; divided by ``substeps_for`` (1 unless stiff).

    Attributes
    ----------
    q_rad, qd_rad_per_s : (2N,) ndarray
        The bending components and their rates.
    pressure_pa : (N, 3) ndarray
        The chambers' true pressures.
    command_pa : (N, 3) ndarray
        The set points the last substep used.
    """

    def __init__(self, params: ChainParameters, lags: tuple[PneumaticLag, ...],
                 substep_s: float = 1e-3) -> None:
        if not 0.0 < substep_s <= 1e-3:
            raise ValueError(f"substep_s must be in (0, 0.001], got {substep_s!r}")
        self.params = params
        self.lags = tuple(lags)
        self.substep_s = substep_s / substeps_for(params, substep_s)
        n = params.n_segments
        self._seg = segment_constants(params, self.lags)
        self._gravity = np.asarray(params.gravity_mps2, dtype=float)
        self._work = _work_arrays(n)
        self._state = np.zeros(7 * n)
        self._held = np.zeros((1, 3 * n))
        self.command_pa = np.zeros((n, 3))
        self.t_s = 0.0

    @property
    def q_rad(self) -> np.ndarray:
        return self._state[:2 * self.params.n_segments].copy()

    @property
    def qd_rad_per_s(self) -> np.ndarray:
        n = self.params.n_segments
        return self._state[2 * n:4 * n].copy()

    @property
    def pressure_pa(self) -> np.ndarray:
        n = self.params.n_segments
        return self._state[4 * n:].reshape(n, 3).copy()

    def set_state(self, q_rad: np.ndarray, qd_rad_per_s: np.ndarray,
                  pressure_pa: np.ndarray | None = None) -> None:
        """Put the plant at (q, q_dot) [rad, rad/s] with chamber pressures (N, 3) [Pa] (0)."""
        n = self.params.n_segments
        self._state[:2 * n] = np.asarray(q_rad, dtype=float).reshape(2 * n)
        self._state[2 * n:4 * n] = np.asarray(qd_rad_per_s, dtype=float).reshape(2 * n)
        self._state[4 * n:] = (0.0 if pressure_pa is None
                               else np.asarray(pressure_pa, dtype=float).reshape(3 * n))

    def qdd_rad_per_s2(self) -> np.ndarray:
        """q_ddot (2N,) now: the kernel at the current state and chamber pressures."""
        n = self.params.n_segments
        out = np.empty(2 * n)
        _qdd(self._state[:2 * n].copy(), self._state[2 * n:4 * n].copy(),
             self._state[4 * n:].copy(), self._seg, self._gravity, self._work, out)
        return out

    def tip_kinematics(self) -> np.ndarray:
        """(N, 3, 3, 4): each segment end's [R | p], its time derivative and its second, now."""
        return tip_kinematics(self.q_rad, self.qd_rad_per_s, self.qdd_rad_per_s2(),
                              self._seg, self._work)

    def advance(self, duration_s: float, command_pa: np.ndarray | CommandSchedule) -> None:
        """Advance ``duration_s`` (whole substeps plus one shorter remainder) under the set
        points ``command_pa``: (N, 3) [Pa] held, or a CommandSchedule whose ``set_points_pa``
        is (rows, N, 3) or (rows, 3N), sampled at the substep's start."""
        if duration_s <= 1e-12:
            return
        n = self.params.n_segments
        h = self.substep_s
        n_full = int(duration_s / h + 1e-9)
        h_last = duration_s - n_full * h
        if h_last <= 1e-12:
            h_last = 0.0
        if isinstance(command_pa, CommandSchedule):
            rows = np.asarray(command_pa.set_points_pa, dtype=float)
            set_points = np.ascontiguousarray(rows.reshape(rows.shape[0], 3 * n))
            t0, dt = command_pa.t0_s, command_pa.dt_s
        else:
            set_points = self._held
            set_points[0] = np.asarray(command_pa, dtype=float).reshape(3 * n)
            t0, dt = 0.0, 0.0
        row = _integrate(self._state, self.t_s, set_points, t0, dt, n_full, h, h_last,
                         self._seg, self._gravity, self._work)
        self.command_pa = set_points[row].reshape(n, 3).copy()
        self.t_s += n_full * h + h_last

    def advance_through(self, times_s: np.ndarray, schedule: CommandSchedule,
                        want_qdd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``advance(t - t_s, schedule)`` to every t of ``times_s`` in turn, in one compiled
        loop: the same states, to the last bit, as that many calls.

        Parameters
        ----------
        times_s : (E,) array_like
            Non-decreasing times [s] (one not after the plant's time leaves it where it is).
        schedule : CommandSchedule
            The set points, as for ``advance``.
        want_qdd : (E,) bool array_like, optional
            Where to evaluate q_ddot (``qdd_rad_per_s2``'s kernel); everywhere by default.

        Returns
        -------
        states : (E, 7N) ndarray
            [q (2N) [rad], q_dot (2N) [rad/s], p (3N) [Pa]] at each time.
        qdd : (E, 2N) ndarray
            q_ddot [rad/s^2] there (0 where not wanted).
        """
        n = self.params.n_segments
        times = np.ascontiguousarray(times_s, dtype=float)
        wanted = (np.ones(times.size, dtype=np.bool_) if want_qdd is None
                  else np.ascontiguousarray(want_qdd, dtype=np.bool_))
        if wanted.shape != times.shape:
            raise ValueError(f"want_qdd: expected shape {times.shape}, got {wanted.shape}")
        rows = np.asarray(schedule.set_points_pa, dtype=float)
        set_points = np.ascontiguousarray(rows.reshape(rows.shape[0], 3 * n))
        states, qdd = np.zeros((times.size, 7 * n)), np.zeros((times.size, 2 * n))
        self.t_s, row = _advance_through(self._state, self.t_s, times, wanted, set_points,
                                         schedule.t0_s, schedule.dt_s, self.substep_s,
                                         self._seg, self._gravity, self._work, states, qdd)
        if row >= 0:
            self.command_pa = set_points[row].reshape(n, 3).copy()
        return states, qdd


def tip_kinematics(q_rad: np.ndarray, qd_rad_per_s: np.ndarray, qdd_rad_per_s2: np.ndarray,
                   seg: np.ndarray, work: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """(N, 3, 3, 4) [T, dT/dt, d^2T/dt^2] of every segment end in the base frame, exactly (the
    generated partial derivatives, chained), for ``seg = segment_constants(...)``."""
    n = seg.shape[0]
    work = _work_arrays(n) if work is None else work
    out = np.zeros((n, 3, 3, 4))
    _tip_kinematics(np.ascontiguousarray(q_rad, dtype=float),
                    np.ascontiguousarray(qd_rad_per_s, dtype=float),
                    np.ascontiguousarray(qdd_rad_per_s2, dtype=float), seg, work, out)
    return out


def kernel_qdd(q_rad: np.ndarray, qd_rad_per_s: np.ndarray, p_chambers_pa: np.ndarray,
               params: ChainParameters) -> np.ndarray:
    """The compiled q_ddot (2N,) [rad/s^2] at one state: model.chain_dynamics.dynamics's twin
    (for tests and one-off calls; the plant keeps its constants and scratch)."""
    n = params.n_segments
    seg = segment_constants(params, (PneumaticLag(),) * n)
    out = np.empty(2 * n)
    _qdd(np.asarray(q_rad, dtype=float).copy(), np.asarray(qd_rad_per_s, dtype=float).copy(),
         np.asarray(p_chambers_pa, dtype=float).reshape(3 * n).copy(), seg,
         np.asarray(params.gravity_mps2, dtype=float), _work_arrays(n), out)
    return out


def benchmark(simulated_s: float = 5.0) -> list[tuple[int, int, float, float]]:
    """(N, substeps, wall and CPU seconds per simulated second) for N = 1..4 segments of
    robots/arm3.toml's values (0.2 m, 0.2 kg, table B.1's K, D, alpha, Izz), hanging, under a
    sinusoidal pressure schedule sampled at 1 kHz (the compile excluded; the CPU time is this
    process's, the fairer figure on a shared machine)."""
    rows = []
    for n in range(1, 5):
        segment = SegmentParameters(length_m=0.2, mass_kg=0.2, axial_inertia_kgm2=0.02)
        params = ChainParameters(segments=(segment,) * n, gravity_mps2=(0.0, 0.0, 9.8))
        plant = ChainPlant(params, (PneumaticLag(),) * n)
        t = np.arange(0.0, simulated_s + 1e-3, 1e-3)
        set_points = np.zeros((len(t), n, 3))
        set_points[:, :, 2] = 1e5 * (1.0 - np.cos(2.0 * math.pi * 0.5 * t))[:, None]
        set_points[:, :, 0] = 1e5 * (1.0 - np.sin(2.0 * math.pi * 0.3 * t))[:, None]
        schedule = CommandSchedule(0.0, 1e-3, set_points)
        plant.advance(0.01, schedule)  # compile (or load the cache)
        plant.set_state(np.zeros(2 * n), np.zeros(2 * n))
        plant.t_s = 0.0
        start, start_cpu = time.perf_counter(), time.process_time()
        plant.advance(simulated_s, schedule)
        wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
        if not np.all(np.isfinite(plant.q_rad)):
            raise RuntimeError(f"N = {n}: the benchmark's run went to NaN")
        rows.append((n, round(1e-3 / plant.substep_s), wall / simulated_s, cpu / simulated_s))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the chain plant's speed for N = 1..4")
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per N")
    args = parser.parse_args(argv)
    print(f"{'N':>2} {'substeps':>8} {'wall s / sim s':>15} {'x real time':>12} "
          f"{'CPU s / sim s':>14} {'x (CPU)':>8}")
    for n, substeps, per_s, cpu_s in benchmark(args.seconds):
        print(f"{n:>2} {substeps:>8} {per_s:>15.5f} {1.0 / per_s:>12.0f} {cpu_s:>14.5f} "
              f"{1.0 / cpu_s:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
