"""Taichi kernels of the device-resident dynamic relaxation (docs/physics.md section 6): the
residual and the heavy-ball update on device arrays, so that a GPU iteration moves only the
members' residual norms to the host, every `solver.check_every` iterations.

Displacements, velocities and forces are (B, N) arrays of 3-vectors (the force kernel's
layout); the preconditioner's vectors are (B, 3N) f64 rows (mg_kernels' layout).
"""

import taichi as ti

i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
f1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
f2 = ti.types.ndarray(dtype=ti.f64, ndim=2)


@ti.kernel
def residual(fext: ti.types.ndarray(ndim=2), f: ti.types.ndarray(ndim=2),
             free: ti.types.ndarray(ndim=1), act: i1, R: f2, rn2: f1):
    """Section 6: r = (f_ext - f_int(u)) on the free dofs, packed as the rows of R, and its
    squared norm per member (inactive members untouched)."""
    for b in rn2:
        if act[b]:
            rn2[b] = 0.0
    for b, n in ti.ndrange(f.shape[0], f.shape[1]):
        if act[b]:
            s = ti.f64(0.0)
            for k in ti.static(range(3)):
                r = ti.cast(fext[b, n][k] - f[b, n][k], ti.f64) * free[n][k]
                R[b, 3 * n + k] = r
                s += r * r
            rn2[b] += s


@ti.kernel
def heavy_ball(Z: f2, free: ti.types.ndarray(ndim=1), alpha: f1, beta: f1, act: i1,
               v: ti.types.ndarray(ndim=2), u: ti.types.ndarray(ndim=2),
               u_real: ti.types.ndarray(ndim=2), cast: ti.template()):
    """Section 6: v <- beta v + alpha M^-1 r, u <- u + v for the members act; with `cast`
    the force kernel's f32 copy u_real follows the f64 state u."""
    for b, n in ti.ndrange(u.shape[0], u.shape[1]):
        if act[b]:
            for k in ti.static(range(3)):
                v[b, n][k] = beta[b] * v[b, n][k] + alpha[b] * Z[b, 3 * n + k] * free[n][k]
                u[b, n][k] += v[b, n][k]
            if ti.static(cast):
                u_real[b, n] = ti.cast(u[b, n], ti.f32)


@ti.kernel
def rayleigh(R: f2, Z: f2, free: ti.types.ndarray(ndim=1), v: ti.types.ndarray(ndim=2),
             act: i1, Rp: f2, Zp: f2, have: i1, num: f1, den: f1):
    """Section 6: the Rayleigh quotient's parts along the last update v, num = dr . dz and
    den = -dr . v (dr = r - r_prev, dz = M^-1 dr; zero without a previous iterate), then
    r and M^-1 r become the previous ones."""
    for b in num:
        if act[b]:
            num[b], den[b] = 0.0, 0.0
    for b, i in ti.ndrange(R.shape[0], R.shape[1]):
        if act[b]:
            z = Z[b, i] * free[i // 3][i % 3]
            if have[b]:
                dr = R[b, i] - Rp[b, i]
                num[b] += dr * (z - Zp[b, i])
                den[b] -= dr * v[b, i // 3][i % 3]
            Rp[b, i], Zp[b, i] = R[b, i], z
    for b in have:
        if act[b]:
            have[b] = 1


@ti.kernel
def restart(b: ti.i32, u0: ti.types.ndarray(ndim=2), u: ti.types.ndarray(ndim=2),
            v: ti.types.ndarray(ndim=2), have: i1, num: f1):
    """A member that diverged restarts from the step's start, at rest, without history."""
    for n in range(u.shape[1]):
        u[b, n] = u0[b, n]
        v[b, n] = ti.Vector.zero(ti.f64, 3)
    have[b], num[b] = 0, 0.0
