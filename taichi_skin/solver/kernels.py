"""Taichi kernels of the large-strain Zener lattice (docs/physics.md sections 4-5).

Element: trilinear hexahedron with a mean-dilatation volumetric term: the deviatoric stress at
the 8 Gauss points, one pressure per cell from J_bar = v / V (current over reference volume,
both integrated exactly). The split follows from the energy
W = sum_g w_g W_dev(dev H_g) + V W_vol(ln J_bar), so it passes the patch test on distorted
cells, is objective, and does not lock at nu = 0.45.

Constitutive law: corotated Hencky-strain Zener (Latorre & Montans), per quadrature point:
    H = ln U = 1/2 ln C,   T = 2 G_inf dev H + K_inf tr H I + Q_dev + q_vol I   (rotated Kirchhoff)
    Q_dev(n+1) = a_d Q_dev(n) + b_d (dev H(n+1) - dev H(n)),  a = exp(-dt/tau), b = 2 G1 tau/dt (1-a)
    q_vol(n+1) = a_v q_vol(n) + b_v (ln J(n+1) - ln J(n)),   b_v = K1 tau_v/dt (1-a_v)
    P = F U^-1 T U^-1  (= tau F^-T with tau = R T R^T),  f_a = - sum_g P grad_X N_a w_g det J_g.

The ring element of the axisymmetric lattice is the same routine over its 4 Gauss points, with
4 real rows (dN/dr, 0, dN/dz) and 4 hoop rows (0, N/r, 0) acting on (0, u_r, 0): F in the
(r, theta, z) frame with F_theta_theta = 1 + u_r / r, the hoop rows' theta forces folded back
onto u_r (lattice.py), every integral per radian (weights r det J).

Every field carries a leading ensemble (batch) axis b: B parameter sets of one lattice.
Extra stress terms (effects) plug in through `terms`: objects with @ti.func methods
`stress(b, e, g, lay, H, devH, lnJ, commit) -> 3x3` (rotated Kirchhoff, added to T).
"""


import gc
import weakref

import numpy as np

from ..lattice import HEX_CORNERS, shape_gradients_ref  # noqa: F401  (the element's)
from .runtime import init

# the Zener parameters the element reads per member and cell: moduli (Pa) and the
# exponential integrator's factors of the step (docs/physics.md section 5)
CELL_PARAMS = ("G_inf", "K_inf", "a_d", "b_d", "a_v", "b_v")


def build_kernels(lattice, batch: int = 1, n_layers: int | None = None, arch="cpu",
                  precision="f64", small_strain: bool = False, terms=(), owner=None):
    """The kernel object for one lattice shape: compiled once per (shape, members, layers,
    kinematics, precision) and reused by later simulations of the same shape (a fit or a
    study builds many), unless its previous owner is still alive. Effect terms carry their
    own fields, so kernels with terms are never shared; nor are kernels without an owner.

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The lattice (its nodes, cells, Gauss points, layer of each cell).
    batch : int
        Ensemble members B.
    n_layers : int, optional
        Layers of the per-layer fields (default the lattice's).
    arch, precision : str
        "cpu" | "cuda" | "vulkan" | "auto"; "f64" | "f32".
    small_strain : bool
        The linear (small-strain) element instead of the Hencky one.
    terms : sequence
        Effect stress terms compiled into the force kernel (Effect.term()).
    owner : object, optional
        The Simulation that holds the kernels (shared kernels are lent to one owner at a time).

    Returns
    -------
    LatticeKernels
        The fields (u, f, state, per-cell parameters) and the kernels on them.
    """
    ti, real = init(arch, precision)
    L = n_layers or len(lattice.layer_names)
    cls = _make_class(ti, real)
    if terms or owner is None:
        return cls(lattice, batch, L, small_strain, list(terms))
    key = (real, lattice.geometry, lattice.n_nodes, lattice.n_cells, batch, L,
           bool(small_strain))
    pool = _POOL.setdefault(key, [])
    for attempt in range(2):
        for k in pool:
            if k.owner() is None:
                k.load_lattice(lattice)
                k.reset_state()
                k.claim(owner)
                return k
        gc.collect()                     # owners kept alive only by reference cycles
    k = cls(lattice, batch, L, small_strain, [])
    k.claim(owner)
    pool.append(k)
    return k


_POOL = {}
_CLASS = {}


def _make_class(ti, real):
    if real in _CLASS:
        return _CLASS[real]
    eps = 1e-15 if real == ti.f64 else 1e-7

    @ti.func
    def log1p(x):
        """ln(1 + x), accurate for the small strains that f32 would otherwise round away."""
        r = ti.log(1.0 + x)
        if ti.abs(x) < ti.static(1e-3 if real == ti.f64 else 1e-2):   # series error < eps
            r = x * (1.0 - x * (0.5 - x * (1.0 / 3.0 - x * (0.25 - 0.2 * x))))
        return r

    small_x = ti.static(1e-3 if real == ti.f64 else 1e-2)     # series below: error < eps
    tiny = ti.static(1e-300 if real == ti.f64 else 1e-30)

    @ti.func
    def log1p_over_x(x):
        """ln(1 + x) / x, the first divided difference of ln (docs/physics.md 5)."""
        r = 1.0 - x * (0.5 - x * (1.0 / 3.0 - x * (0.25 - 0.2 * x)))
        if ti.abs(x) >= small_x:
            r = ti.log(1.0 + x) / x
        return r

    @ti.func
    def hencky(E):
        """H = 1/2 ln(I + 2E) and U^-1 = (I + 2E)^(-1/2) from the Green strain E (docs/physics.md 5):
        eigenvalues w1 >= w2 >= w3 in closed form (trigonometric), the two spectral functions
        by Newton's divided-difference form f(E) = f[w1] I + f[w1,w2] (E - w1) +
        f[w1,w2,w3] (E - w1)(E - w2), each divided difference written without cancellation
        (series where eigenvalues nearly coincide). Near a double eigenvalue the closed form's
        eigenvalue error (~ sqrt(eps) of the deviator) enters only multiplied by the squared
        gaps: accurate at equal eigenvalues without iterative (Jacobi) rotations."""
        I = ti.Matrix.identity(real, 3)
        q = E.trace() / 3.0
        B = E - q * I
        p2 = ((B[0, 0] ** 2 + B[1, 1] ** 2 + B[2, 2] ** 2) / 6.0
              + (B[0, 1] ** 2 + B[0, 2] ** 2 + B[1, 2] ** 2) / 3.0)
        w1, w2, w3 = q, q, q
        if p2 > tiny:
            p = ti.sqrt(p2)
            r = ti.min(ti.max(0.5 * (B / p).determinant(), -1.0), 1.0)
            phi = ti.acos(r) / 3.0
            c, sn = ti.cos(phi), ti.sqrt(3.0) * ti.sin(phi)
            w1, w2, w3 = q + 2.0 * p * c, q - p * (c - sn), q - p * (c + sn)
        d12, d23 = 2.0 * (w1 - w2), 2.0 * (w2 - w3)          # y_i - y_j, y = 1 + 2w (C)
        y1 = ti.max(1.0 + 2.0 * w1, 1e-30)
        y2 = ti.max(1.0 + 2.0 * w2, 1e-30)
        y3 = ti.max(1.0 + 2.0 * w3, 1e-30)
        # ln: h(w) = ln(y) / 2, h[a,b] = L(ya,yb), h[a,b,c] = 2 L(ya,yb,yc) (L: of ln in y)
        L12 = log1p_over_x(d12 / y2) / y2
        L23 = log1p_over_x(d23 / y3) / y3
        dx, dz = d12 / y2, -d23 / y2
        L123 = 0.0
        if dx - dz < small_x:            # Taylor of L(y1,y2,y3) about y2, to 4th order
            hk, ser, sgn = 1.0, -0.5, 1.0
            for k in ti.static(range(1, 5)):
                hk = hk * dx + dz ** k                    # complete homogeneous h_k(dx, dz)
                ser += sgn * hk / (k + 2.0)
                sgn = -sgn
            L123 = ser / (y2 * y2)
        else:
            L123 = (L12 - L23) / (d12 + d23)
        E1 = E - w1 * I
        E12 = E1 @ (E - w2 * I)
        H = 0.5 * log1p(ti.max(2.0 * w1, -1.0 + 1e-30)) * I + L12 * E1 + 2.0 * L123 * E12
        # inverse stretch r(w) = y^(-1/2): both divided differences in closed form
        s1, s2, s3 = ti.sqrt(y1), ti.sqrt(y2), ti.sqrt(y3)
        R12 = -2.0 / (s1 * s2 * (s1 + s2))
        R123 = 4.0 * (s1 + s2 + s3) / (s1 * s2 * s3 * (s1 + s2) * (s2 + s3) * (s1 + s3))
        Uinv = (1.0 / s1) * I + R12 * E1 + R123 * E12
        return H, Uinv

    @ti.func
    def hencky_ring(E):
        """hencky() for the block form of a ring cell's Green strain (E_rt = E_tz = 0): the
        r-z block by the same divided differences over its two eigenvalues
        w1,2 = m +- d (f(E) = f[w2] I + f[w1,w2] (E - w2 I), exact for a 2x2 block), the hoop
        part E_tt on its own: no trigonometric eigen-solve."""
        I = ti.Matrix.identity(real, 3)
        p, q, s, t = E[0, 0], E[0, 2], E[2, 2], E[1, 1]
        m = 0.5 * (p + s)
        d = ti.sqrt(0.25 * (p - s) ** 2 + q * q)
        w1, w2 = m + d, m - d
        y1 = ti.max(1.0 + 2.0 * w1, 1e-30)
        y2 = ti.max(1.0 + 2.0 * w2, 1e-30)
        L12 = log1p_over_x(2.0 * d * 2.0 / y2) / y2        # h[w1, w2], y1 - y2 = 4 d
        s1, s2 = ti.sqrt(y1), ti.sqrt(y2)
        R12 = -2.0 / (s1 * s2 * (s1 + s2))                 # r[w1, w2] of r = y^(-1/2)
        B = E - w2 * I                                     # the block minus w2 (its t entry
        B[1, 1] = 0.0                                      # is handled apart)
        H = 0.5 * log1p(ti.max(2.0 * w2, -1.0 + 1e-30)) * I + L12 * B
        Uinv = (1.0 / s2) * I + R12 * B
        yt = ti.max(1.0 + 2.0 * t, 1e-30)
        H[1, 1] = 0.5 * log1p(ti.max(2.0 * t, -1.0 + 1e-30))
        Uinv[1, 1] = 1.0 / ti.sqrt(yt)
        return H, Uinv

    @ti.func
    def det_minus_one(A):
        """det(I + A) - 1 without cancellation: tr A + (tr^2 A - tr A^2) / 2 + det A."""
        tr = A.trace()
        return tr + 0.5 * (tr * tr - (A @ A).trace()) + A.determinant()

    m3 = ti.types.ndarray(dtype=ti.types.matrix(3, 3, real), ndim=1)

    @ti.kernel
    def hencky_nd(E: m3, H: m3, Uinv: m3):
        """hencky() on an array of Green strains (for the tests: against numpy's eigh)."""
        for i in E:
            H[i], Uinv[i] = hencky(E[i])

    @ti.kernel
    def hencky_ring_nd(E: m3, H: m3, Uinv: m3):
        """hencky_ring() on an array of block-form Green strains (for the tests)."""
        for i in E:
            H[i], Uinv[i] = hencky_ring(E[i])

    @ti.data_oriented
    class LatticeKernels:
        def __init__(self, lattice, B, n_layers, small_strain, terms):
            self.B, self.C, self.N, self.L = B, lattice.n_cells, lattice.n_nodes, n_layers
            self.small = small_strain
            self.ring = lattice.geometry == "axisymmetric"
            self.NG = lattice.points_per_cell            # Gauss points per cell
            self.terms = terms
            self.real = real
            self.np_real = np.float64 if real == ti.f64 else np.float32
            N, C = self.N, self.C
            self.hexes = ti.Vector.field(8, ti.i32, C)
            self.layer = ti.field(ti.i32, C)
            NG = self.NG
            self.Gp = ti.Matrix.field(8, 3, real, (C, NG))   # grad_X N at the Gauss points
            self.wp = ti.field(real, (C, NG))                # det(dX/dxi) there (ring: r det)
            self.u = ti.Vector.field(3, real, (B, N))
            self.f = ti.Vector.field(3, real, (B, N))
            self.active = ti.field(ti.i32, B)
            # the active members' indices: the force loops run over them only, so that the
            # threads share the cells of a lone active member instead of idling on the rest
            self.act_idx = ti.field(ti.i32, B)
            self.n_act = ti.field(ti.i32, ())
            self.bad_cell = ti.field(ti.i32, B)          # 1 + first cell with det F <= 0
            for name in CELL_PARAMS:         # per member and cell (depth-dependent allowed)
                setattr(self, name, ti.field(real, (B, C)))
            self.Qd = ti.Matrix.field(3, 3, real, (B, C, NG))   # Maxwell deviatoric overstress
            self.Hd = ti.Matrix.field(3, 3, real, (B, C, NG))   # dev H at the last step
            self.qv = ti.field(real, (B, C))                     # Maxwell volumetric overstress
            self.lnJ = ti.field(real, (B, C))                    # ln J_c at the last step
            self.sig = ti.Vector.field(6, real, (B, C))          # cell-mean Cauchy stress
            self.dq2 = ti.field(real, B)     # sum |Q(n+1) - Q(n)|^2 dV: adaptive time steps
            self.q2 = ti.field(real, B)      # sum |Q(n+1)|^2 dV
            self.owner = None
            self.load_lattice(lattice)

        # ---- host helpers --------------------------------------------------------------
        def load_lattice(self, lattice):
            """Geometry and layer map of a lattice of this shape (thicknesses may differ)."""
            self.hexes.from_numpy(lattice.element_nodes.astype(np.int32))
            G, detJ = lattice.element_gradients()           # one host computation per lattice
            self.Gp.from_numpy(np.ascontiguousarray(G, dtype=np.float64))
            self.wp.from_numpy(np.ascontiguousarray(detJ, dtype=np.float64))
            self.layer.from_numpy(lattice.cell_layer_id.astype(np.int32))
            self._cell_layer = np.asarray(lattice.cell_layer_id, dtype=np.int64)
            self.set_active(np.ones(self.B, bool))

        def set_active(self, mask):
            """The members the force kernels compute (B booleans); the others keep their f."""
            mask = np.asarray(mask, bool)
            idx = np.flatnonzero(mask).astype(np.int32)
            self.active.from_numpy(mask.astype(np.int32))
            self.act_idx.from_numpy(np.concatenate([idx, np.zeros(self.B - idx.size, np.int32)]))
            self.n_act[None] = int(idx.size)

        def claim(self, owner):
            self.owner = weakref.ref(owner)

        def set_layer_params(self, name, values):
            """One of CELL_PARAMS from per-layer values (B, n_layers): every cell its layer's."""
            self.set_cell_params(name, np.asarray(values, dtype=np.float64)[:, self._cell_layer])

        def set_cell_params(self, name, values):
            """One of CELL_PARAMS per member and cell, values (B, n_cells)."""
            getattr(self, name).from_numpy(np.ascontiguousarray(values, dtype=np.float64))

        def reset_state(self):
            for fld in (self.Qd, self.Hd, self.qv, self.lnJ, self.u, self.f, self.bad_cell):
                fld.fill(0)

        # ---- element routine -----------------------------------------------------------
        @ti.func
        def element(self, b, e, mode, u: ti.template(), f: ti.template()):
            """docs/physics.md 4-5: nodal forces of cell e (mode 0), plus history commit (1),
            the cell-mean Cauchy stress of the trial step at u (2: read it before commit), or
            the overstress change of the trial step (3). The force kernel passes the constant
            0 (its other branches fold away); one state kernel serves modes 1-3 at run time,
            so the element is compiled twice, not four times."""
            lay = self.layer[e]
            Gm = self.G_inf[b, e]
            ad, bd = self.a_d[b, e], self.b_d[b, e]
            Ue = self.element_displacements(b, e, u)
            I = ti.Matrix.identity(real, 3)
            fe = ti.Matrix.zero(real, 8, 3)
            sig = ti.Matrix.zero(real, 3, 3)
            # mean dilatation: J_bar = v / V with v and dv/dx_a integrated at the 8 points
            V0 = 0.0
            dvol = 0.0                                   # v - V, summed without cancellation
            dv = ti.Matrix.zero(real, 8, 3)
            # deviatoric terms at the Gauss points
            for g in range(ti.static(self.NG)):
                Gg, detJ = self.Gp[e, g], self.wp[e, g]
                A = Ue.transpose() @ Gg                  # displacement gradient
                F = I + A
                cofF = I
                Jm1 = A.trace()
                if ti.static(not self.small):
                    Jm1 = det_minus_one(A)
                    cofF = (1.0 + Jm1) * F.inverse().transpose()
                Jg = 1.0 + Jm1
                V0 += detJ
                dvol += Jm1 * detJ
                dv += Gg @ cofF.transpose() * detJ
                H = ti.Matrix.zero(real, 3, 3)
                Uinv = I
                lnJ = 0.0
                if ti.static(self.small):
                    H = 0.5 * (A + A.transpose())
                    lnJ = H.trace()
                else:
                    if Jg <= 0:
                        ti.atomic_max(self.bad_cell[b], e + 1)
                    E = 0.5 * (A + A.transpose() + A.transpose() @ A)            # Green E
                    if ti.static(self.ring):
                        H, Uinv = hencky_ring(E)
                    else:
                        H, Uinv = hencky(E)
                    lnJ = H.trace()
                devH = H - (lnJ / 3.0) * I
                Q = ad * self.Qd[b, e, g] + bd * (devH - self.Hd[b, e, g])
                T = 2.0 * Gm * devH + Q
                for t in ti.static(self.terms):
                    T += t.stress(b, e, g, lay, H, devH, lnJ, mode)
                P = T
                if ti.static(not self.small):
                    P = F @ Uinv @ T @ Uinv
                fe += Gg @ P.transpose() * detJ
                if mode == 1 or mode == 3:
                    self.dq2[b] += (Q - self.Qd[b, e, g]).norm_sqr() * detJ
                    self.q2[b] += Q.norm_sqr() * detJ
                if mode == 1:
                    self.Qd[b, e, g] = Q
                    self.Hd[b, e, g] = devH
                if mode == 2:
                    if ti.static(self.small):
                        sig += (1.0 / self.NG) * P
                    else:
                        sig += (1.0 / (self.NG * Jg)) * (P @ F.transpose())
            p_J = self.volumetric(b, e, mode, dvol, V0)
            fe += p_J * dv
            if mode == 2:
                sig += p_J * I
                self.sig[b, e] = ti.Vector([sig[0, 0], sig[1, 1], sig[2, 2],
                                            sig[1, 2], sig[0, 2], sig[0, 1]])
            elif mode != 3:
                self.scatter(b, e, fe, f)

        @ti.func
        def element_displacements(self, b, e, u: ti.template()):
            """The cell's nodal displacements (8, 3); a ring cell's hoop rows (0, u_r, 0)."""
            Ue = ti.Matrix.zero(real, 8, 3)
            for a in ti.static(range(8)):
                if ti.static(self.ring and a >= 4):
                    Ue[a, 1] = u[b, self.hexes[e][a]][0]
                else:
                    Ue[a, :] = u[b, self.hexes[e][a]]
            return Ue

        @ti.func
        def volumetric(self, b, e, mode, dvol, V0):
            """docs/physics.md 4-5: one pressure per cell, p = K ln J_bar + q_v (Kirchhoff),
            from J_bar - 1 = dvol / V0; returns p / J_bar; commits q_v, ln J_bar (mode 1)."""
            Jbm1 = dvol / V0
            Jb = 1.0 + Jbm1
            if Jb <= 0:
                ti.atomic_max(self.bad_cell[b], e + 1)
            lnJb = log1p(ti.max(Jbm1, -1.0 + 1e-30))
            Jdiv = Jb
            if ti.static(self.small):
                lnJb = Jbm1
                Jdiv = 1.0
            q = self.a_v[b, e] * self.qv[b, e] + self.b_v[b, e] * (lnJb - self.lnJ[b, e])
            p = self.K_inf[b, e] * lnJb + q
            if mode == 1 or mode == 3:
                self.dq2[b] += 3.0 * (q - self.qv[b, e]) ** 2 * V0
                self.q2[b] += 3.0 * q * q * V0
            if mode == 1:
                self.qv[b, e] = q
                self.lnJ[b, e] = lnJb
            return p / Jdiv

        @ti.func
        def scatter(self, b, e, fe, f: ti.template()):
            """Add the cell's nodal forces to f; a ring cell's hoop-row force acts on u_r."""
            for a in ti.static(range(4 if self.ring else 8)):
                n = self.hexes[e][a]
                fa = fe[a, :]
                if ti.static(self.ring):
                    fa = ti.Vector([fa[0] + fe[a + 4, 1], 0.0, fa[2]])
                f[b, n] += fa

        # ---- kernels ----------------------------------------------------------------------
        # Each kernel exists twice: on the fields (u, f) and on external arrays (numpy on the
        # CPU: zero copy, the dynamic relaxation's hot path).
        @ti.func
        def _force(self, u: ti.template(), f: ti.template()):
            for i, n in ti.ndrange(self.n_act[None], self.N):
                f[self.act_idx[i], n] = ti.Vector.zero(real, 3)
            for i, e in ti.ndrange(self.n_act[None], self.C):
                self.element(self.act_idx[i], e, 0, u, f)

        @ti.kernel
        def internal_force_nd(self, u: ti.types.ndarray(dtype=ti.math.vec3, ndim=2),
                              f: ti.types.ndarray(dtype=ti.math.vec3, ndim=2)):
            """f = f_int(u): docs/physics.md section 4 (sum of P grad N over quadrature points),
            on external arrays (numpy on the CPU: zero copy, the relaxation's hot path)."""
            self._force(u, f)

        def internal_force(self):
            """f = f_int(u) on the fields u, f (through host copies: not a hot path)."""
            u = np.ascontiguousarray(self.u.to_numpy(), dtype=self.np_real)
            f = np.zeros_like(u)
            self.internal_force_nd(u, f)
            self.f.from_numpy(f)

        @ti.kernel
        def state(self, mode: ti.i32):
            """The cell state at the trial u (docs/physics.md sections 4-5): commit of the Maxwell
            overstress (mode 1), cell-mean Cauchy stress (2), overstress change (3)."""
            for b, n in ti.ndrange(self.B, self.N):      # (top-level loops: the tests inside)
                if mode == 1:
                    self.f[b, n] = ti.Vector.zero(real, 3)
            for b in range(self.B):
                if mode != 2:
                    self.dq2[b] = 0.0
                    self.q2[b] = 0.0
            for b, e in ti.ndrange(self.B, self.C):
                self.element(b, e, mode, self.u, self.f)

        def commit(self):
            """Accept the converged step: Maxwell overstress update, docs/physics.md section 5."""
            self.state(1)

        def overstress_change(self):
            """|Q(n+1) - Q(n)| and |Q(n+1)| of the trial step, no commit (rate-driven dt)."""
            self.state(3)

        def cauchy(self):
            """Cell-mean Cauchy stress sigma = tau / J (docs/physics.md section 4)."""
            self.state(2)

    LatticeKernels.hencky_nd = staticmethod(hencky_nd)
    LatticeKernels.hencky_ring_nd = staticmethod(hencky_ring_nd)
    _CLASS[real] = LatticeKernels
    return LatticeKernels


def hencky_strain(E, arch="cpu", precision="f64", ring=False):
    """(H, U^-1) of the kernels' spectral routine for Green strains E (n, 3, 3); ring: the
    ring element's block routine (E_rt = E_tz = 0).

    Parameters
    ----------
    E : numpy.ndarray
        Green strains, (n, 3, 3).
    arch, precision : str
    ring : bool

    Returns
    -------
    H, U_inv : numpy.ndarray
        The Hencky strains 1/2 ln(I + 2E) and the inverse stretches (I + 2E)^-1/2, (n, 3, 3).
    """
    ti, real = init(arch, precision)
    cls = _make_class(ti, real)
    dt = np.float64 if real == ti.f64 else np.float32
    E = np.ascontiguousarray(E, dtype=dt)
    H, Ui = np.zeros_like(E), np.zeros_like(E)
    (cls.hencky_ring_nd if ring else cls.hencky_nd)(E, H, Ui)
    return H, Ui
