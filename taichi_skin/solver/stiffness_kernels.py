"""Taichi kernel of the element tangents of the assembled stiffness (docs/physics.md section 6: the
preconditioner), parallel over cells; `stiffness._element_tangents` is the numpy reference.

For a unit displacement of node a along i, delta E = sym(f_i n_a^T) with f_i the i-th row of
F and n_a = grad_X N_a, so every product the tangent needs is one of three dot products:
    delta E_A : delta E_B = 1/2 ((f_i . f_j)(n_a . n_b) + (f_i . n_b)(f_j . n_a)),
    tr delta E_A = f_i . n_a,
which is cheaper than forming the 24 strain tensors. Always f64 (a host-side build).
"""

import taichi as ti

f1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
f2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
f3 = ti.types.ndarray(dtype=ti.f64, ndim=3)
f4 = ti.types.ndarray(dtype=ti.f64, ndim=4)


@ti.kernel
def element_tangents(G: f4, detJ: f2, G_cell: f1, K_cell: f1, ue: f3, S: f3,
                     deformed: ti.template(), stressed: ti.template(), out: f3):
    """docs/physics.md 6: out[c] = G_c Kd + K_c bbar bbar^T / V + Kg, with the deviatoric part
    Kd = sum_g 2 w (dE_A : dE_B - tr dE_A tr dE_B / 3), the mean dilatation bbar = sum_g w
    tr dE, and (stressed) the initial-stress part Kg = sum_g w (n_a . S n_b) delta_ij.
    G (C, n_gp, 8 rows, 3), detJ (C, n_gp), ue (C, 8, 3) (deformed), S (C, 3, 3) (stressed)."""
    for c in range(G.shape[0]):
        for A, B in ti.ndrange(24, 24):
            out[c, A, B] = 0.0
        V = ti.f64(0.0)
        bbar = ti.Vector.zero(ti.f64, 24)
        Sm = ti.Matrix.zero(ti.f64, 3, 3)
        if ti.static(stressed):
            for k, m in ti.static(ti.ndrange(3, 3)):
                Sm[k, m] = S[c, k, m]
        for g in range(G.shape[1]):
            w = detJ[c, g]
            V += w
            F = ti.Matrix.identity(ti.f64, 3)
            if ti.static(deformed):
                for a in range(8):
                    for i, k in ti.static(ti.ndrange(3, 3)):
                        F[i, k] += ue[c, a, i] * G[c, g, a, k]
            FF = F @ F.transpose()
            for a in range(8):
                na = ti.Vector([G[c, g, a, 0], G[c, g, a, 1], G[c, g, a, 2]])
                fna = F @ na                                  # f_i . n_a, i = 0..2
                for i in ti.static(range(3)):
                    bbar[3 * a + i] += w * fna[i]
                for b in range(8):
                    nb = ti.Vector([G[c, g, b, 0], G[c, g, b, 1], G[c, g, b, 2]])
                    fnb = F @ nb
                    nn = na.dot(nb)
                    geo = ti.f64(0.0)
                    if ti.static(stressed):
                        geo = w * na.dot(Sm @ nb)
                    for i, j in ti.static(ti.ndrange(3, 3)):
                        ee = 0.5 * (FF[i, j] * nn + fnb[i] * fna[j])
                        kd = 2.0 * w * (ee - fna[i] * fnb[j] / 3.0)
                        v = G_cell[c] * kd
                        if ti.static(i == j):
                            v += geo
                        out[c, 3 * a + i, 3 * b + j] += v
        for A, B in ti.ndrange(24, 24):
            out[c, A, B] += K_cell[c] * bbar[A] * bbar[B] / V
