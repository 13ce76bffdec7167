"""N constant-curvature segments in series bending in 3-D: kinematics, dynamics, linearisation.

State: q = (Delta_x_1, Delta_y_1, ..., Delta_x_N, Delta_y_N) [rad], the bending components of
Della Santina, Bicchi and Rus (IEEE RA-L 5(2), 2020) per segment, base to tip (bend angle
sqrt(Dx^2 + Dy^2), bending direction atan2(Dy, Dx): no singularity at the straight pose), and
q_dot [rad/s]; input: the chambers' gauge pressures p [Pa], shape (N, 3). Eq 3.1 and 3.9 of
the thesis, generalised:

    M(q) q_ddot + C(q, q_dot) q_dot + G(q) = Q(p) - K (q - q_rest) - D q_dot

with K, D per segment on each bending component and Q(p) of ``model.chain_parameters``.

How the terms are computed (Lagrange with homogeneous transforms): each segment's body b has
the pose T_b(q) = P_(j-1)(q) H_j(q_j) in the base frame (P_(j-1) the product of the previous
segments' tip transforms, H_j the body frame in segment j's base frame, both from
``model.chain_generated``) and the pseudo-inertia J_b = diag(Sigma_b, m_b), Sigma = tr(I)/2 - I
for the inertia I = diag(I_b, I_b, I_a) about its centre of mass, so its kinetic energy is
tr(T_b' J_b T_b'^T) / 2. Then, with d_k = d/dq_k,

    M_kl       = sum_b tr(d_k T_b J_b d_l T_b^T)
    (C q_dot)_k = sum_b tr(d_k T_b J_b A_b^T),  A_b = sum_lm d_l d_m T_b q_dot_l q_dot_m
    G_k        = -sum_b m_b g . d_k x_b

(d/dt dT/dq_dot_k - dT/dq_k = sum_b tr(d_k T_b J_b T_b''^T) and T_b'' = sum_l d_l T_b q_ddot_l
+ A_b). ``dynamics`` propagates T_b, its first derivatives and A_b along the chain by the
product rule; ``linearise`` propagates the full partial derivatives to order three and
differentiates the terms exactly (no finite differences). The generated code is the thesis's
mass model per segment (``model/derive_chain.py``): with N = 1 and the bend in the x-z plane
this is the planar model of ``model.dynamics`` (tested to 1e-12).
"""

from __future__ import annotations

import math

import numpy as np

from model import chain_generated as gen
from model.chain_parameters import ChainParameters, SegmentParameters

Pose = tuple[np.ndarray, np.ndarray]

# position in gen.DERIVATIVES of d^k/dq_a dq_b ... (a, b, ... in {0: Dx, 1: Dy}), per order k
_INDEX = {
    order: np.array(
        [gen.DERIVATIVES.index((order - sum(axes), sum(axes)))
         for axes in np.ndindex(*(2,) * order)]
    ).reshape((2,) * order)
    for order in range(1, 4)
}


def finite_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape``, finite, or a ValueError naming it."""
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: must be finite, got {array.tolist()!r}")
    return array


def _homogeneous(flat: tuple[float, ...], n_derivatives: int) -> np.ndarray:
    """Generated [R | p] rows -> (2 frames, n_derivatives, 4, 4): the pose gets (0, 0, 0, 1)."""
    out = np.zeros((2, n_derivatives, 4, 4))
    out[:, :, :3, :] = np.asarray(flat).reshape(2, n_derivatives, 3, 4)
    out[:, 0, 3, 3] = 1.0
    return out


def _pseudo_inertia(segment: SegmentParameters) -> np.ndarray:
    """diag(Sigma, m) [kg m^2 and kg] of the segment's body in its own frame, (4,)."""
    ib, ia = segment.bending_inertia_kgm2, segment.axial_inertia_kgm2
    # Sigma = tr(I)/2 - I for I = diag(ib, ib, ia): the second moments of the mass
    return np.array([0.5 * ia, 0.5 * ia, ib - 0.5 * ia, segment.mass_kg])


def forward_kinematics(q_rad: np.ndarray, params: ChainParameters) -> list[Pose]:
    """The pose of every segment's end (tip frame) in the base frame.

    Parameters
    ----------
    q_rad : (2N,) array_like
        Bending components (Dx_1, Dy_1, ..., Dx_N, Dy_N) [rad].
    params : ChainParameters

    Returns
    -------
    list of N (R, p)
        R : (3, 3) rotation of segment j's tip frame (its z along the arc's tangent);
        p : (3,) its origin [m].
    """
    return [pose for pose, _ in _poses(q_rad, params)]


def body_poses(q_rad: np.ndarray, params: ChainParameters) -> list[Pose]:
    """The pose of every segment's body frame (centre of mass at the chord's midpoint, turned
    by half the bend) in the base frame: list of N (R (3, 3), p (3,) [m])."""
    return [body for _, body in _poses(q_rad, params)]


def _poses(q_rad: np.ndarray, params: ChainParameters) -> list[tuple[Pose, Pose]]:
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    prefix = np.eye(4)
    out = []
    for j, segment in enumerate(params.segments):
        local = _homogeneous(gen.segment_poses(q[2 * j], q[2 * j + 1], segment.length_m), 1)
        body = prefix @ local[1, 0]
        prefix = prefix @ local[0, 0]
        out.append(((prefix[:3, :3].copy(), prefix[:3, 3].copy()),
                    (body[:3, :3].copy(), body[:3, 3].copy())))
    return out


def backbone_m(q_rad: np.ndarray, params: ChainParameters,
               points_per_segment: int = 10) -> np.ndarray:
    """Points along the arm's backbone in the base frame, base to tip (what a viewer draws).

    A constant-curvature segment's first fraction s of its length is itself a constant-
    curvature arc: length s L_j, bending components s (Dx_j, Dy_j) (the bend angle is the
    curvature times the length; the direction is the same). Each point is that arc's end
    pose (the generated segment pose) after the full segments before it.

    Parameters
    ----------
    q_rad : (2N,) array_like
        Bending components (Dx_1, Dy_1, ..., Dx_N, Dy_N) [rad].
    params : ChainParameters
    points_per_segment : int
        Points per segment after the base point, evenly spaced along its arc (>= 1).

    Returns
    -------
    (N points_per_segment + 1, 3) ndarray
        The base's origin, then each segment's points; the last row is the tip
        (``forward_kinematics(q_rad, params)[-1][1]``) [m].
    """
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    if points_per_segment < 1:
        raise ValueError(f"points_per_segment must be >= 1, got {points_per_segment!r}")
    prefix = np.eye(4)
    out = [np.zeros(3)]
    for j, segment in enumerate(params.segments):
        for s in np.arange(1, points_per_segment + 1) / points_per_segment:
            local = _homogeneous(gen.segment_poses(s * q[2 * j], s * q[2 * j + 1],
                                                   s * segment.length_m), 1)
            out.append((prefix @ local[0, 0])[:3, 3])
        prefix = prefix @ _homogeneous(gen.segment_poses(q[2 * j], q[2 * j + 1],
                                                         segment.length_m), 1)[0, 0]
    return np.array(out)


def chamber_allocation(params: ChainParameters) -> np.ndarray:
    """dQ/dp: (2N, 3N) [N m/Pa], block diagonal alpha_j (g_i cos a_i; g_i sin a_i) (eq 3.2-3.3
    generalised; p flattened segment by segment)."""
    n = params.n_segments
    out = np.zeros((2 * n, 3 * n))
    for j, segment in enumerate(params.segments):
        out[2 * j:2 * j + 2, 3 * j:3 * j + 3] = (
            segment.alpha_nm_per_pa * np.array(segment.chamber_directions()))
    return out


def chamber_forces(p_chambers_pa: np.ndarray, params: ChainParameters) -> np.ndarray:
    """Q(p) [N m], (2N,): the generalised force of the chambers' pressures p, (N, 3) [Pa]."""
    p = finite_array("p_chambers_pa", p_chambers_pa, (params.n_segments, 3))
    return chamber_allocation(params) @ p.reshape(-1)


def chamber_lengths_m(q_rad: np.ndarray, params: ChainParameters) -> np.ndarray:
    """(N, 3) [m]: chamber i of segment j, at radius r opposite its direction a_i, is
    L + r (Dx cos a_i + Dy sin a_i) long under constant curvature (what Q's virtual work uses).
    """
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    out = np.empty((params.n_segments, 3))
    for j, segment in enumerate(params.segments):
        a = np.asarray(segment.chamber_angles_rad)
        out[j] = segment.length_m + segment.chamber_radius_m * (
            q[2 * j] * np.cos(a) + q[2 * j + 1] * np.sin(a))
    return out


def _spring_and_damper(q: np.ndarray, qd: np.ndarray, params: ChainParameters) -> np.ndarray:
    """K (q - q_rest) + D q_dot [N m], (2N,)."""
    k = np.repeat([s.stiffness_nm_per_rad for s in params.segments], 2)
    d = np.repeat([s.damping_nms_per_rad for s in params.segments], 2)
    rest = np.concatenate([s.rest_bend_rad for s in params.segments])
    return k * (q - rest) + d * qd


def _terms(
    q: np.ndarray, qd: np.ndarray, params: ChainParameters, inertial: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M (2N, 2N), C q_dot (2N,), G (2N,) by the forward recursion over the segments
    (``inertial`` False: G alone, M and C q_dot left at 0; what the static torque needs)."""
    n = params.n_coordinates
    g_vec = np.asarray(params.gravity_mps2)
    mass = np.zeros((n, n))
    coriolis = np.zeros(n)
    gravity = np.zeros(n)
    prefix = np.eye(4)            # P_(j-1)
    prefix_d = np.zeros((n, 4, 4))  # d P_(j-1) / dq
    prefix_v = np.zeros((4, 4))   # dP_(j-1)/dt
    prefix_a = np.zeros((4, 4))   # d^2 P_(j-1)/dt^2 at q_ddot = 0
    for j, segment in enumerate(params.segments):
        block = slice(2 * j, 2 * j + 2)
        local = _homogeneous(
            gen.segment_poses_d2(q[2 * j], q[2 * j + 1], segment.length_m), 6)
        value = local[:, 0]                                   # (2, 4, 4): tip, body
        d1 = local[:, _INDEX[1]]                              # (2, 2, 4, 4)
        # every frame f of this segment in the base frame, by the product rule
        world_d = np.einsum("aij,fjk->faik", prefix_d, value)
        world_d[:, block] += np.einsum("ij,fajk->faik", prefix, d1)
        if not inertial:
            gravity -= segment.mass_kg * world_d[1, :, :3, 3] @ g_vec
            prefix, prefix_d = prefix @ value[0], world_d[0]
            continue
        v = qd[block]
        d2 = local[:, _INDEX[2]]                              # (2, 2, 2, 4, 4)
        vel = np.einsum("a,faij->fij", v, d1)                 # local dT/dt
        acc = np.einsum("a,b,fabij->fij", v, v, d2)           # local d^2T/dt^2, q_ddot = 0
        world_a = (np.einsum("ij,fjk->fik", prefix_a, value)
                   + 2.0 * np.einsum("ij,fjk->fik", prefix_v, vel)
                   + np.einsum("ij,fjk->fik", prefix, acc))
        body_d, body_a = world_d[1, :, :3], world_a[1, :3]
        weights = _pseudo_inertia(segment)
        mass += np.einsum("kij,j,lij->kl", body_d, weights, body_d)
        coriolis += np.einsum("kij,j,ij->k", body_d, weights, body_a)
        gravity -= segment.mass_kg * body_d[:, :, 3] @ g_vec
        prefix_v, prefix_a = (prefix_v @ value[0] + prefix @ vel[0], world_a[0])
        prefix, prefix_d = prefix @ value[0], world_d[0]
    return mass, coriolis, gravity


def mass_matrix(q_rad: np.ndarray, params: ChainParameters) -> np.ndarray:
    """M(q) [kg m^2], (2N, 2N), symmetric positive definite."""
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    return _terms(q, np.zeros_like(q), params)[0]


def coriolis_vector(
    q_rad: np.ndarray, qd_rad_per_s: np.ndarray, params: ChainParameters
) -> np.ndarray:
    """C(q, q_dot) q_dot [N m], (2N,): the Coriolis and centrifugal terms of eq 3.1."""
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    qd = finite_array("qd_rad_per_s", qd_rad_per_s, (params.n_coordinates,))
    return _terms(q, qd, params)[1]


def gravity_vector(q_rad: np.ndarray, params: ChainParameters) -> np.ndarray:
    """G(q) = dV_gravity/dq [N m], (2N,)."""
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    return _terms(q, np.zeros_like(q), params, inertial=False)[2]


def dynamics(
    q_rad: np.ndarray, qd_rad_per_s: np.ndarray, p_chambers_pa: np.ndarray,
    params: ChainParameters,
) -> np.ndarray:
    """q_ddot of eq 3.9 generalised: M^-1 (Q(p) - C q_dot - G - K (q - q_rest) - D q_dot).

    Parameters
    ----------
    q_rad : (2N,) array_like
        Bending components [rad].
    qd_rad_per_s : (2N,) array_like
        Their rates [rad/s].
    p_chambers_pa : (N, 3) array_like
        Chamber gauge pressures per segment [Pa].
    params : ChainParameters

    Returns
    -------
    (2N,) ndarray
        q_ddot [rad/s^2].
    """
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    qd = finite_array("qd_rad_per_s", qd_rad_per_s, (params.n_coordinates,))
    force = chamber_forces(p_chambers_pa, params)
    mass, coriolis, gravity = _terms(q, qd, params)
    return np.linalg.solve(mass, force - coriolis - gravity - _spring_and_damper(q, qd, params))


def kinetic_energy(q_rad: np.ndarray, qd_rad_per_s: np.ndarray, params: ChainParameters) -> float:
    """q_dot^T M(q) q_dot / 2 [J]."""
    qd = finite_array("qd_rad_per_s", qd_rad_per_s, (params.n_coordinates,))
    return 0.5 * float(qd @ mass_matrix(q_rad, params) @ qd)


def potential_energy(q_rad: np.ndarray, params: ChainParameters) -> float:
    """Gravity plus springs [J]: -sum_j m_j g . x_j + sum_j K_j |q_j - q_rest_j|^2 / 2."""
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    g_vec = np.asarray(params.gravity_mps2)
    energy = 0.0
    for segment, (_, centre) in zip(params.segments, body_poses(q, params), strict=True):
        energy -= segment.mass_kg * float(g_vec @ centre)
    for j, segment in enumerate(params.segments):
        bend = q[2 * j:2 * j + 2] - np.asarray(segment.rest_bend_rad)
        energy += 0.5 * segment.stiffness_nm_per_rad * float(bend @ bend)
    return energy


class _Jet:
    """A 4 x 4 transform and its partial derivatives to order 3 in the n coordinates:
    value (4, 4), d1 (n, 4, 4), d2 (n, n, 4, 4), d3 (n, n, n, 4, 4)."""

    def __init__(self, value, d1, d2, d3):
        self.value, self.d1, self.d2, self.d3 = value, d1, d2, d3

    @classmethod
    def identity(cls, n: int) -> _Jet:
        return cls(np.eye(4), np.zeros((n, 4, 4)), np.zeros((n, n, 4, 4)),
                   np.zeros((n, n, n, 4, 4)))

    @classmethod
    def local(cls, frame: np.ndarray, n: int, block: slice) -> _Jet:
        """One generated frame (10, 4, 4) of a segment whose coordinates are ``block``."""
        jet = cls.identity(n)
        jet.value = frame[0]
        jet.d1[block] = frame[_INDEX[1]]
        jet.d2[block, block] = frame[_INDEX[2]]
        jet.d3[block, block, block] = frame[_INDEX[3]]
        return jet

    def __matmul__(self, other: _Jet) -> _Jet:
        """The product's derivatives by Leibniz's rule."""
        a, b = self, other
        mm = np.einsum
        value = a.value @ b.value
        d1 = mm("aij,jk->aik", a.d1, b.value) + mm("ij,ajk->aik", a.value, b.d1)
        d2 = (mm("abij,jk->abik", a.d2, b.value) + mm("aij,bjk->abik", a.d1, b.d1)
              + mm("bij,ajk->abik", a.d1, b.d1) + mm("ij,abjk->abik", a.value, b.d2))
        d3 = (mm("abcij,jk->abcik", a.d3, b.value)
              + mm("abij,cjk->abcik", a.d2, b.d1) + mm("acij,bjk->abcik", a.d2, b.d1)
              + mm("bcij,ajk->abcik", a.d2, b.d1)
              + mm("aij,bcjk->abcik", a.d1, b.d2) + mm("bij,acjk->abcik", a.d1, b.d2)
              + mm("cij,abjk->abcik", a.d1, b.d2)
              + mm("ij,abcjk->abcik", a.value, b.d3))
        return _Jet(value, d1, d2, d3)


def linearise(
    q_rad: np.ndarray, qd_rad_per_s: np.ndarray, p_chambers_pa: np.ndarray,
    params: ChainParameters,
) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx and B = df/du of x_dot = f(x, u) = (q_dot, q_ddot) at a state, exactly.

    The chain's counterpart of eq 3.11-3.15 (model.dynamics.jacobians), for control:

    * d q_ddot/dq     = M^-1 (-dM/dq q_ddot - d(C q_dot)/dq - dG/dq - K)
    * d q_ddot/dq_dot = M^-1 (-d(C q_dot)/dq_dot - D)
    * d q_ddot/dp     = M^-1 dQ/dp

    with every derivative of M, C q_dot and G from the generated partial derivatives of the
    segments' poses (to order 3).

    Parameters
    ----------
    q_rad, qd_rad_per_s : (2N,) array_like
        The state [rad, rad/s].
    p_chambers_pa : (N, 3) array_like
        The chamber pressures [Pa] (u flattened segment by segment).
    params : ChainParameters

    Returns
    -------
    a : (4N, 4N) ndarray
        ((0, I), (d q_ddot/dq, d q_ddot/dq_dot)).
    b : (4N, 3N) ndarray
        ((0), (d q_ddot/dp)) [rad/s^2/Pa].
    """
    q = finite_array("q_rad", q_rad, (params.n_coordinates,))
    qd = finite_array("qd_rad_per_s", qd_rad_per_s, (params.n_coordinates,))
    force = chamber_forces(p_chambers_pa, params)
    n = params.n_coordinates
    g_vec = np.asarray(params.gravity_mps2)
    mass, mass_dq = np.zeros((n, n)), np.zeros((n, n, n))  # mass_dq[c] = dM/dq_c
    cor, cor_dq, cor_dqd = np.zeros(n), np.zeros((n, n)), np.zeros((n, n))
    grav, grav_dq = np.zeros(n), np.zeros((n, n))
    prefix = _Jet.identity(n)
    mm = np.einsum
    for j, segment in enumerate(params.segments):
        block = slice(2 * j, 2 * j + 2)
        local = _homogeneous(gen.segment_poses_d3(q[2 * j], q[2 * j + 1], segment.length_m), 10)
        body = prefix @ _Jet.local(local[1], n, block)
        prefix = prefix @ _Jet.local(local[0], n, block)
        w = _pseudo_inertia(segment)
        d1, d2, d3 = body.d1[:, :3], body.d2[:, :, :3], body.d3[:, :, :, :3]
        acc = mm("lmij,l,m->ij", d2, qd, qd)            # A_b
        acc_dq = mm("clmij,l,m->cij", d3, qd, qd)       # dA_b/dq_c
        acc_dqd = 2.0 * mm("cmij,m->cij", d2, qd)       # dA_b/dq_dot_c
        mass += mm("kij,j,lij->kl", d1, w, d1)
        mass_dq += mm("ckij,j,lij->ckl", d2, w, d1) + mm("kij,j,clij->ckl", d1, w, d2)
        cor += mm("kij,j,ij->k", d1, w, acc)
        cor_dq += mm("ckij,j,ij->kc", d2, w, acc) + mm("kij,j,cij->kc", d1, w, acc_dq)
        cor_dqd += mm("kij,j,cij->kc", d1, w, acc_dqd)
        grav -= segment.mass_kg * d1[:, :, 3] @ g_vec
        grav_dq -= segment.mass_kg * d2[:, :, :, 3] @ g_vec  # symmetric in (c, k)
    k = np.repeat([s.stiffness_nm_per_rad for s in params.segments], 2)
    d = np.repeat([s.damping_nms_per_rad for s in params.segments], 2)
    qdd = np.linalg.solve(mass, force - cor - grav - _spring_and_damper(q, qd, params))
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = np.linalg.solve(mass, -mm("ckl,l->kc", mass_dq, qdd) - cor_dq - grav_dq
                                - np.diag(k))
    a[n:, n:] = np.linalg.solve(mass, -cor_dqd - np.diag(d))
    b = np.zeros((2 * n, 3 * params.n_segments))
    b[n:] = np.linalg.solve(mass, chamber_allocation(params))
    return a, b


def bend_angle_rad(q_rad: np.ndarray, params: ChainParameters) -> np.ndarray:
    """Each segment's bend angle Delta = sqrt(Dx^2 + Dy^2) [rad], (N,)."""
    q = finite_array("q_rad", q_rad, (params.n_coordinates,)).reshape(-1, 2)
    return np.hypot(q[:, 0], q[:, 1])


def bend_components_rad(bend_rad: float, direction_rad: float) -> tuple[float, float]:
    """(Dx, Dy) = bend (cos direction, sin direction) [rad] for one segment."""
    return bend_rad * math.cos(direction_rad), bend_rad * math.sin(direction_rad)
