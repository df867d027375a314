"""Taichi kernels of the multigrid V-cycle (docs/physics.md section 6): the fictitious mass of the
dynamic relaxation applied on the device, without a host round trip of the vectors.

Vectors are (m, n) arrays: one row per ensemble member. Operators are CSR (row pointer, column
index, value). The z-line blocks are solved with their banded Cholesky factors, stored per dof
as ub[d, s] = U[d - s, d] (s = 0..BAND; the lines are 3 dofs per node, neighbours k +- 1, so
the half-bandwidth is 5). Arithmetic is f64 whatever the precision of the force kernel.
"""

import taichi as ti

BAND = 5

i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
f1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
f2 = ti.types.ndarray(dtype=ti.f64, ndim=2)


@ti.func
def _row(ip: ti.template(), ix: ti.template(), a: ti.template(), x: ti.template(), j, i):
    s = ti.f64(0.0)
    for p in range(ip[i], ip[i + 1]):
        s += a[p] * x[j, ix[p]]
    return s


@ti.func
def _line(ip: ti.template(), ix: ti.template(), a: ti.template(), ub: ti.template(), line, line_dofs, x: ti.template(), b: ti.template(), t: ti.template(), j):
    """x_L += A_LL^-1 (b - A x)_L on one z-line: block Gauss-Seidel with the line's banded
    Cholesky factor (section 6)."""
    d0 = line * line_dofs
    d1 = d0 + line_dofs
    for d in range(d0, d1):                              # local residual
        t[j, d] = b[j, d] - _row(ip, ix, a, x, j, d)
    for d in range(d0, d1):                              # U^T y = r
        s = t[j, d]
        for k in ti.static(range(1, BAND + 1)):
            if d - k >= d0:
                s -= ub[d, k] * t[j, d - k]
        t[j, d] = s / ub[d, 0]
    for dd in range(line_dofs):                          # U dx = y
        d = d1 - 1 - dd
        s = t[j, d]
        for k in ti.static(range(1, BAND + 1)):
            if d + k < d1:
                s -= ub[d + k, k] * t[j, d + k]
        t[j, d] = s / ub[d, 0]
    for d in range(d0, d1):
        x[j, d] += t[j, d]


@ti.kernel
def down(ip: i1, ix: i1, a: f1, ub: f2, lines: i1, c0: ti.i32, c1: ti.i32, c2: ti.i32,
         c3: ti.i32, c4: ti.i32, line_dofs: ti.i32, x: f2, b: f2, t: f2,
         rp: i1, rx: i1, ra: f1, bc: f2, sweeps: ti.template(), act: i1):
    """One level on the way down (section 6): x = 0, z-line Gauss-Seidel sweeps over the 4
    colours (lines[c_k:c_k+1]: colour k; lines of one colour share no cell, so they run in
    parallel), r = b - A x, restriction bc = P^T r. Top-level loops run in order. Rows j
    with act[j] = 0 (converged members) are skipped."""
    for j, i in x:
        if act[j]:
            x[j, i] = 0.0
    cuts = ti.Vector([c0, c1, c2, c3, c4])
    for _s, c in ti.static(ti.ndrange(sweeps, 4)):
        for j, q in ti.ndrange(x.shape[0], (cuts[c], cuts[c + 1])):
            if act[j]:
                _line(ip, ix, a, ub, lines[q], line_dofs, x, b, t, j)
    for j, i in x:
        if act[j]:
            t[j, i] = b[j, i] - _row(ip, ix, a, x, j, i)
    for j, i in bc:
        if act[j]:
            bc[j, i] = _row(rp, rx, ra, t, j, i)


@ti.kernel
def up(ip: i1, ix: i1, a: f1, ub: f2, lines: i1, c0: ti.i32, c1: ti.i32, c2: ti.i32,
       c3: ti.i32, c4: ti.i32, line_dofs: ti.i32, x: f2, b: f2, t: f2,
       pp: i1, px: i1, pa: f1, xc: f2, sweeps: ti.template(), act: i1):
    """One level on the way up (section 6): prolongation x += P xc, then the sweep in the
    reverse colour order (the cycle stays symmetric)."""
    for j, i in x:
        if act[j]:
            x[j, i] += _row(pp, px, pa, xc, j, i)
    cuts = ti.Vector([c0, c1, c2, c3, c4])
    for _s, c in ti.static(ti.ndrange(sweeps, 4)):
        for j, q in ti.ndrange(x.shape[0], (cuts[3 - c], cuts[4 - c])):
            if act[j]:
                _line(ip, ix, a, ub, lines[q], line_dofs, x, b, t, j)


@ti.kernel
def dense_solve(Ainv: f2, b: f2, x: f2, act: i1):
    """x = A^-1 b on the coarsest level (its inverse precomputed: a few hundred dofs)."""
    for j, i in x:
        if act[j]:
            s = ti.f64(0.0)
            for k in range(b.shape[1]):
                s += Ainv[i, k] * b[j, k]
            x[j, i] = s


# --- the host cycle for several members (docs/physics.md section 6; `_line` in the other layout):
# vectors (n, mc) of 4-member chunks, member-minor, so that one pass over a row of A serves
# 4 members. The level is in its colour order (precondition._Level.perm): the lines of a
# colour are the consecutive lines l0:l1, and the operator is stored negated (t = b + (-A) x).

v4 = ti.types.vector(4, ti.f64)
c2 = ti.types.ndarray(dtype=v4, ndim=2)


@ti.func
def _row4(ip: ti.template(), ix: ti.template(), a: ti.template(), x: ti.template(), i, jc):
    s = v4(0.0)
    for p in range(ip[i], ip[i + 1]):
        s += a[p] * x[ix[p], jc]
    return s


@ti.func
def _line4(ip: ti.template(), ix: ti.template(), na: ti.template(), ub: ti.template(), line,
           line_dofs, x: ti.template(), b: ti.template(), t: ti.template(), jc):
    """x_L += A_LL^-1 (b - A x)_L on one z-line for 4 members (section 6)."""
    d0 = line * line_dofs
    d1 = d0 + line_dofs
    for d in range(d0, d1):                              # local residual
        t[d, jc] = b[d, jc] + _row4(ip, ix, na, x, d, jc)
    for d in range(d0, d1):                              # U^T y = r
        s = t[d, jc]
        for k in ti.static(range(1, BAND + 1)):
            if d - k >= d0:
                s -= ub[d, k] * t[d - k, jc]
        t[d, jc] = s / ub[d, 0]
    for dd in range(line_dofs):                          # U dx = y
        d = d1 - 1 - dd
        s = t[d, jc]
        for k in ti.static(range(1, BAND + 1)):
            if d + k < d1:
                s -= ub[d + k, k] * t[d + k, jc]
        t[d, jc] = s / ub[d, 0]
    for d in range(d0, d1):
        x[d, jc] += t[d, jc]


@ti.kernel
def down4(ip: i1, ix: i1, na: f1, ub: f2, l0: ti.i32, l1: ti.i32, l2: ti.i32, l3: ti.i32,
          l4: ti.i32, line_dofs: ti.i32, x: c2, b: c2, t: c2, rp: i1, rx: i1, ra: f1, bc: c2,
          sweeps: ti.template()):
    """One level on the way down (section 6), as `down`: x = 0, the z-line Gauss-Seidel
    sweeps over the colours (lines l_k:l_k+1), r = b - A x, bc = P^T r."""
    for i, jc in x:
        x[i, jc] = v4(0.0)
    cuts = ti.Vector([l0, l1, l2, l3, l4])
    for _s, c in ti.static(ti.ndrange(sweeps, 4)):
        for q, jc in ti.ndrange((cuts[c], cuts[c + 1]), x.shape[1]):
            _line4(ip, ix, na, ub, q, line_dofs, x, b, t, jc)
    for i, jc in x:
        t[i, jc] = b[i, jc] + _row4(ip, ix, na, x, i, jc)
    for i, jc in bc:
        bc[i, jc] = _row4(rp, rx, ra, t, i, jc)


@ti.kernel
def up4(ip: i1, ix: i1, na: f1, ub: f2, l0: ti.i32, l1: ti.i32, l2: ti.i32, l3: ti.i32,
        l4: ti.i32, line_dofs: ti.i32, x: c2, b: c2, t: c2, pp: i1, px: i1, pa: f1, xc: c2,
        sweeps: ti.template()):
    """One level on the way up (section 6), as `up`: x += P xc, the sweeps in reverse order."""
    for i, jc in x:
        x[i, jc] += _row4(pp, px, pa, xc, i, jc)
    cuts = ti.Vector([l0, l1, l2, l3, l4])
    for _s, c in ti.static(ti.ndrange(sweeps, 4)):
        for q, jc in ti.ndrange((cuts[3 - c], cuts[4 - c]), x.shape[1]):
            _line4(ip, ix, na, ub, q, line_dofs, x, b, t, jc)
