"""Tiny dense linear algebra on tuples of floats for 2-state filters (faster than numpy here).

DESIGN.md measured a 2-state EKF step at 1.1 us in plain floats against 19 us with numpy:
arrays this small are dominated by numpy's per-call overhead.
"""

from __future__ import annotations

Matrix = list[list[float]]


def matmul(a: Matrix, b: Matrix) -> Matrix:
    """a (n x k) @ b (k x m)."""
    bt = list(zip(*b, strict=True))
    return [[sum(x * y for x, y in zip(row, col, strict=True)) for col in bt] for row in a]


def transpose(a: Matrix) -> Matrix:
    return [list(col) for col in zip(*a, strict=True)]


def add(a: Matrix, b: Matrix) -> Matrix:
    return [[x + y for x, y in zip(ra, rb, strict=True)] for ra, rb in zip(a, b, strict=True)]


def sub(a: Matrix, b: Matrix) -> Matrix:
    return [[x - y for x, y in zip(ra, rb, strict=True)] for ra, rb in zip(a, b, strict=True)]


def inverse(a: Matrix) -> Matrix:
    """Inverse of a small square matrix by Gauss-Jordan elimination with partial pivoting.

    Raises
    ------
    ZeroDivisionError
        If the matrix is singular to working precision.
    """
    n = len(a)
    m = [list(row) + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(a)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))
        if m[pivot][col] == 0.0:
            raise ZeroDivisionError("singular matrix")
        m[col], m[pivot] = m[pivot], m[col]
        inv = 1.0 / m[col][col]
        m[col] = [v * inv for v in m[col]]
        for r in range(n):
            if r != col and m[r][col] != 0.0:
                factor = m[r][col]
                m[r] = [v - factor * w for v, w in zip(m[r], m[col], strict=True)]
    return [row[n:] for row in m]


def symmetrize2(p: Matrix) -> Matrix:
    off = 0.5 * (p[0][1] + p[1][0])
    return [[p[0][0], off], [off, p[1][1]]]


def is_spd2(p: Matrix) -> bool:
    """Symmetric positive definite (2 x 2): exact symmetry, positive diagonal and determinant."""
    return p[0][1] == p[1][0] and p[0][0] > 0.0 and p[0][0] * p[1][1] - p[0][1] * p[1][0] > 0.0
