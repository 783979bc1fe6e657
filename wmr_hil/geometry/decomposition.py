"""Decomposing the planar-motion homography into theta, q/d* and n*, Fang et al. 2002, eqs. (10)-(11).

Write H's top two rows as H_t = [G | h3] (G 2x2, h3 2x1). Eq. (11) says H_t = R_t(theta) + t n*^T with
R_t = [[cos, sin, 0], [-sin, cos, 0]] and t = [q_x, q_y]/d*. So H_t - R_t(theta) has rank one, and in
particular det(G - R_2(theta)) = 0, which expands to

    cos(theta) (G11 + G22) + sin(theta) (G12 - G21) = det(G) + 1.

That gives two candidate angles theta = psi +- acos((det G + 1)/rho). For each, the rank-one factor of
H_t - R_t gives t and n*, and a closed-form least-squares refit of theta given n* polishes it
(``decomposition_with_normal``).

* Tilted target (n_z* != 0): h3 = t n_z* is non-zero and only the true candidate makes the whole 2x3
  matrix rank one; the other has a large residual.
* Target on a wall (n_z* = 0): h3 = 0 carries nothing and both candidates fit H exactly. Visibility
  (n*^T m_i* > 0, (R n*)^T m_i > 0), a prior on n* and the fact that n* is a constant of the task
  choose between them (``wmr_hil.geometry.estimate``).
* Near H = I (t -> 0) H_t - R_t -> 0 and n* is unobservable: its direction is noise.

``decompose_reference`` and ``decomposition_with_normal_reference`` state this in numpy: read them
first. ``candidate_pair`` and ``candidate_with_normal`` compute the same in plain floats (the servo's
hot path, where numpy calls on 2x3 matrices cost more than their arithmetic); tests hold them equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.homography import TopRows
from wmr_hil.geometry.planar import rotation_from_theta

#: Alternations between the rank-one factor and the closed-form theta refit.
REFINE_ITERATIONS = 2


@dataclass(frozen=True)
class PlanarDecomposition:
    """One solution of H = R(theta) + (q/d*) n*^T.

    theta: rad, eq. (6). q_over_d_star: (3,), [q_x, q_y, 0]/d*. n_star: unit (3,), sign chosen so that
    the target is in front (n*^T m_i* > 0 on average). residual: Frobenius norm of the misfit of H's
    top two rows.
    """

    theta: float
    q_over_d_star: NDArray[np.float64]
    n_star: NDArray[np.float64]
    residual: float

    @property
    def R(self) -> NDArray[np.float64]:
        return rotation_from_theta(self.theta)

    @property
    def translation_norm(self) -> float:
        """|q|/d*: how far from the goal, scaled; n* is unobservable as it goes to 0."""
        return float(np.linalg.norm(self.q_over_d_star))


def _top_rows(H: ArrayLike) -> TopRows:
    H = np.asarray(H, dtype=float)
    if H.shape != (3, 3) or not np.isfinite(H).all():
        raise DegenerateHomographyError(f"H must be a finite 3x3 matrix, got shape {H.shape}")
    h00, h01, h02, h10, h11, h12 = H[:2].ravel().tolist()
    return (h00, h01, h02, h10, h11, h12)


# The matrices here are 2x3: plain float arithmetic is several times faster than numpy calls on them,
# and this runs once per camera frame.
_Top = TopRows


class Candidate(NamedTuple):
    """One solution as plain floats: what the servo's hot path passes around instead of a
    ``PlanarDecomposition`` with its two small arrays (same meaning: q/d* = [t_x, t_y, 0], n* unit)."""

    theta: float
    t_x: float
    t_y: float
    n_x: float
    n_y: float
    n_z: float
    residual: float

    @property
    def n_star(self) -> tuple[float, float, float]:
        return (self.n_x, self.n_y, self.n_z)


def as_decomposition(c: Candidate) -> PlanarDecomposition:
    """The ``PlanarDecomposition`` of a float candidate."""
    return PlanarDecomposition(c.theta, np.array([c.t_x, c.t_y, 0.0]), np.array([c.n_x, c.n_y, c.n_z]), c.residual)


def candidate_with_normal(h: _Top, n0: float, n1: float, n2: float) -> Candidate:
    """``decomposition_with_normal_reference`` on H's top rows, as floats (its formulas, written out).

    theta = atan2(B12 - B21, B11 + B22) with B = H_t (I - n n^T): its cosine and sine are the
    normalized arguments, so theta itself (an atan2) is computed once, where it is reported. Then
    t = D n and the residual ||D - t n^T||_F for D = H_t - R_t(theta), summed term by term
    (||D||^2 - |D n|^2 would cancel down to a sqrt(eps) floor), shared with ``_candidate``.
    """
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if not math.isfinite(norm) or norm < 1e-9:
        raise DegenerateHomographyError(f"n* must be a finite non-zero vector, got {[n0, n1, n2]}")
    n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
    h00, h01, h02, h10, h11, h12 = h
    hn0 = h00 * n0 + h01 * n1 + h02 * n2
    hn1 = h10 * n0 + h11 * n1 + h12 * n2
    # Only B's 2x2 block enters theta.
    y = (h01 - hn0 * n1) - (h10 - hn1 * n0)
    x = (h00 - hn0 * n0) + (h11 - hn1 * n1)
    r = math.hypot(x, y)
    c, s = (x / r, y / r) if r > 0.0 else (1.0, 0.0)  # atan2(0, 0) = 0
    t0, t1, r = _translation_and_residual(h, c, s, n0, n1, n2)
    return Candidate(math.atan2(s, c), t0, t1, n0, n1, n2, r)


def _translation_and_residual(
    h: _Top, c: float, s: float, n0: float, n1: float, n2: float
) -> tuple[float, float, float]:
    """(t_x, t_y, ||D - t n^T||_F): t = D n for D = H_t - R_t(theta) (cos c, sin s), unit n."""
    h00, h01, h02, h10, h11, h12 = h
    d00, d01, d10, d11 = h00 - c, h01 - s, h10 + s, h11 - c
    t0 = d00 * n0 + d01 * n1 + h02 * n2
    t1 = d10 * n0 + d11 * n1 + h12 * n2
    e0, e1, e2 = d00 - t0 * n0, d01 - t0 * n1, h02 - t0 * n2
    e3, e4, e5 = d10 - t1 * n0, d11 - t1 * n1, h12 - t1 * n2
    r = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4 + e5 * e5)
    return t0, t1, r


def decomposition_with_normal(H: ArrayLike, n_star: ArrayLike) -> PlanarDecomposition:
    """Least-squares theta and q/d* for a known unit normal n*: min ||H_t - R_t(theta) - t n*^T||_F.

    For fixed theta the best t is (H_t - R_t) n*. Substituting, with B = H_t (I - n* n*^T), the cost
    is constant minus 2 [cos(theta) (B11 + B22) + sin(theta) (B12 - B21)], so

        theta = atan2(B12 - B21, B11 + B22),  q/d* = (H_t - R_t(theta)) n*.

    This is how a held n* (a constant of the task) is used once it is known.
    """
    n0, n1, n2 = np.asarray(n_star, dtype=float).reshape(3).tolist()
    return as_decomposition(candidate_with_normal(_top_rows(H), n0, n1, n2))


def _candidate(h: _Top, theta: float, m_star_sum: tuple[float, float, float]) -> Candidate:
    """From a root theta, alternate REFINE_ITERATIONS times: n from the rank-one factor of
    D = H_t - R_t(theta), then theta refitted given n (``decomposition_with_normal``).

    The refit and the final t, residual are ``candidate_with_normal``'s lines, term for term (the same
    floating-point operations): this runs four refits per view, and calls cost as much as their
    arithmetic.
    """
    h00, h01, h02, h10, h11, h12 = h
    # D's third column is h3 = (h02, h12) for every theta: its products are formed once.
    h02h02, h02h12, h12h12 = h02 * h02, h02 * h12, h12 * h12
    c, s = math.cos(theta), math.sin(theta)
    n0, n1, n2 = 1.0, 0.0, 0.0
    for _ in range(REFINE_ITERATIONS):
        # Unit right vector v of the rank-one factor sigma u v^T of D, via the 2x2 D D^T.
        d00, d01 = h00 - c, h01 - s
        d10, d11 = h10 + s, h11 - c
        a = d00 * d00 + d01 * d01 + h02h02
        b = d00 * d10 + d01 * d11 + h02h12
        d = d10 * d10 + d11 * d11 + h12h12
        # Dominant eigenvector u of [[a, b], [b, d]] (eigenvalue lam = (a + d)/2 + root): (lam - d, b) or
        # (b, lam - a), whichever has no cancellation. lam - d with a < d would lose all digits when b is
        # tiny (a row of D near zero, e.g. theta ~ 0 and q_x ~ 0) and point u the wrong way.
        half = 0.5 * (a - d)
        root = math.sqrt(half * half + b * b)
        if a >= d:
            u0, u1 = half + root, b
        else:
            u0, u1 = b, root - half
        v0, v1, v2 = u0 * d00 + u1 * d10, u0 * d01 + u1 * d11, u0 * h02 + u1 * h12
        norm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if norm < 1e-300:
            n0, n1, n2 = 1.0, 0.0, 0.0  # D = 0 exactly (H = I): any direction fits, n* is unobservable
        else:
            n0, n1, n2 = v0 / norm, v1 / norm, v2 / norm
        # theta refitted given n (``candidate_with_normal``).
        hn0 = h00 * n0 + h01 * n1 + h02 * n2
        hn1 = h10 * n0 + h11 * n1 + h12 * n2
        y = (h01 - hn0 * n1) - (h10 - hn1 * n0)
        x = (h00 - hn0 * n0) + (h11 - hn1 * n1)
        r = math.hypot(x, y)
        if r > 0.0:
            c, s = x / r, y / r
        else:
            c, s = 1.0, 0.0
    t0, t1, r = _translation_and_residual(h, c, s, n0, n1, n2)
    theta = math.atan2(s, c)
    # Sign that puts the target in front of the desired camera (d* > 0, eq. 8): sum_i n^T m_i* >= 0.
    s0, s1, s2 = m_star_sum
    if n0 * s0 + n1 * s1 + n2 * s2 >= 0.0:
        return Candidate(theta, t0, t1, n0, n1, n2, r)
    return Candidate(theta, -t0, -t1, -n0, -n1, -n2, r)


def candidate_pair(h: _Top, m_star_sum: tuple[float, float, float]) -> tuple[Candidate, Candidate]:
    """``decompose_planar_homography`` on H's top rows, the desired points given by their sum, as floats."""
    g00, g01, g02, g10, g11, g12 = h
    if not math.isfinite(g00 + g01 + g02 + g10 + g11 + g12):
        raise DegenerateHomographyError("H must be a finite 3x3 matrix, got shape (3, 3)")
    P = g00 + g11
    Q = g01 - g10
    rho = math.hypot(P, Q)
    if rho < 1e-9:
        H = np.array([h[:3], h[3:], (0.0, 0.0, 1.0)])
        raise DegenerateHomographyError(f"H has no rotation part (G11+G22 = G12-G21 = 0): {H}")
    psi = math.atan2(Q, P)
    det_plus_one = g00 * g11 - g01 * g10 + 1.0
    # Noise can push the cosine just past 1 near H = I, where both roots merge: clip.
    delta = math.acos(max(-1.0, min(1.0, det_plus_one / rho)))
    a = _candidate(h, psi + delta, m_star_sum)
    b = _candidate(h, psi - delta, m_star_sum)
    return (b, a) if b.residual < a.residual else (a, b)


def decompose_planar_homography(H: ArrayLike, m_star: ArrayLike) -> tuple[PlanarDecomposition, ...]:
    """The two candidate solutions (theta, q/d*, n*) of eq. (10) for a planar-motion H, best fit first.

    Args:
        H: 3x3 Euclidean homography with third row [0, 0, 1] (eq. 11).
        m_star: desired normalized points (N, 3); they fix the sign of n* (target in front, d* > 0).

    Returns two candidates sorted by residual. Near H = I they coincide and n* is noise; for a wall
    target (n_z* = 0) both fit exactly. Raises DegenerateHomographyError when G has no rotation part.
    """
    h = _top_rows(H)
    m_star_sum = np.asarray(m_star, dtype=float).reshape(-1, 3).sum(axis=0).tolist()
    return tuple(as_decomposition(c) for c in candidate_pair(h, (m_star_sum[0], m_star_sum[1], m_star_sum[2])))


def decomposition_with_normal_reference(H: ArrayLike, n_star: ArrayLike) -> PlanarDecomposition:
    """``decomposition_with_normal`` in numpy, as its docstring states it (the reference
    ``candidate_with_normal`` is tested equal to): with H_t = H's top rows and unit n,

        B = H_t (I - n n^T),   theta = atan2(B12 - B21, B11 + B22),
        D = H_t - R_t(theta),  q/d* = D n,   residual = ||D - (q/d*) n^T||_F      (eq. 11)
    """
    H = np.asarray(H, dtype=float)
    n = np.asarray(n_star, dtype=float).reshape(3)
    n = n / np.linalg.norm(n)
    H_t = H[:2]
    B = H_t @ (np.eye(3) - np.outer(n, n))
    theta = math.atan2(B[0, 1] - B[1, 0], B[0, 0] + B[1, 1])
    D = H_t - rotation_from_theta(theta)[:2]
    t = D @ n
    return PlanarDecomposition(theta, np.array([t[0], t[1], 0.0]), n, float(np.linalg.norm(D - np.outer(t, n))))


def decompose_reference(H: ArrayLike, m_star: ArrayLike) -> tuple[PlanarDecomposition, PlanarDecomposition]:
    """``decompose_planar_homography`` in numpy, as the module docstring states it: read this first.

    Eq. (11) makes D = H_t - R_t(theta) rank one, so det(G - R_2(theta)) = 0:

        cos(theta) (G11 + G22) + sin(theta) (G12 - G21) = det(G) + 1,
        theta = psi +- acos((det G + 1) / rho),   psi = atan2(G12 - G21, G11 + G22),  rho = |(P, Q)|.

    From each root, REFINE_ITERATIONS times: n = D's first right singular vector, then theta refitted
    given n (``decomposition_with_normal_reference``). n*'s sign puts the target in front of the
    desired camera, sum_i n*^T m_i* >= 0 (d* > 0, eq. 8). The two candidates, best fit first.
    ``candidate_pair`` computes the same in floats (the servo's hot path; tested equal).
    """
    H = np.asarray(H, dtype=float)
    m_star = np.asarray(m_star, dtype=float).reshape(-1, 3)
    H_t = H[:2]
    P, Q = H[0, 0] + H[1, 1], H[0, 1] - H[1, 0]
    rho = math.hypot(P, Q)
    if rho < 1e-9:
        raise DegenerateHomographyError(f"H has no rotation part (G11+G22 = G12-G21 = 0): {H}")
    delta = math.acos(max(-1.0, min(1.0, (np.linalg.det(H[:2, :2]) + 1.0) / rho)))
    out = []
    for theta in (math.atan2(Q, P) + delta, math.atan2(Q, P) - delta):
        n = np.array([1.0, 0.0, 0.0])
        for _ in range(REFINE_ITERATIONS):
            n = np.linalg.svd(H_t - rotation_from_theta(theta)[:2])[2][0]
            theta = decomposition_with_normal_reference(H, n).theta
        c = decomposition_with_normal_reference(H, n)
        if n @ m_star.sum(axis=0) < 0:
            c = PlanarDecomposition(c.theta, -c.q_over_d_star, -c.n_star, c.residual)
        out.append(c)
    a, b = out
    return (b, a) if b.residual < a.residual else (a, b)
