"""The scene dataclasses every module reads (the contract of docs/design.md) and the z nodes.

A scene file (`scene.load_scene`) maps one to one onto these dataclasses. Keys carry their unit
in the name and are kept as written (mm, MPa, NL/min); SI values come from the helper
properties (`Layer.E_inf_Pa`, `Jet.a_m`, `Scene.depth_m`, ...).

z nodes (`z_node_depths_m`, shared with the lattice): uniform inside every layer but the last
(bottom, HY); the last layer is split at its middle into two halves of cells/2 cells, the upper
half geometric with ratio `hy_growth` (smallest cell at the DE-HY interface), the lower uniform.
So every layer interface, the middle of every layer with an even cell count and the middle of HY
are exact nodes.
"""
import math
from dataclasses import dataclass, field

import numpy as np


class SceneError(ValueError):
    """A scene file or dict that cannot be used; the message is one line naming the key."""


@dataclass
class Layer:
    """One skin layer with its Zener parameters; Scene.layers is ordered top to bottom."""
    name: str
    thickness_mm: float
    E_inf_MPa: float            # this layer's long-term modulus (the paper's E_i)
    E1_MPa: float               # Maxwell branch; 0 = elastic layer
    eta_d_MPa_s: float
    eta_v_MPa_s: float | None   # None: tau_v = tau_d; inf: no volumetric relaxation
    nu: float
    cells: int                  # cells through the thickness (lattice.cells_z)

    @property
    def E_inf_Pa(self) -> float:
        return self.E_inf_MPa * 1e6

    @property
    def E1_Pa(self) -> float:
        return self.E1_MPa * 1e6

    @property
    def eta_d_Pa_s(self) -> float:
        return self.eta_d_MPa_s * 1e6

    @property
    def eta_v_Pa_s(self) -> float | None:
        return None if self.eta_v_MPa_s is None else self.eta_v_MPa_s * 1e6

    @property
    def G_inf_Pa(self) -> float:
        return self.E_inf_Pa / (2 * (1 + self.nu))

    @property
    def K_inf_Pa(self) -> float:
        return self.E_inf_Pa / (3 * (1 - 2 * self.nu))

    @property
    def G1_Pa(self) -> float:
        return self.E1_Pa / (2 * (1 + self.nu))

    @property
    def K1_Pa(self) -> float:
        return self.E1_Pa / (3 * (1 - 2 * self.nu))

    @property
    def tau_d_s(self) -> float:
        """eta_d / (2 G1); inf for an elastic layer (E1 = 0)."""
        return math.inf if self.E1_MPa == 0 else self.eta_d_Pa_s / (2 * self.G1_Pa)

    @property
    def tau_v_s(self) -> float:
        """eta_v / (3 K1); tau_d when eta_v is None, inf when eta_v is inf or E1 = 0."""
        if self.eta_v_MPa_s is None:
            return self.tau_d_s
        if math.isinf(self.eta_v_MPa_s) or self.E1_MPa == 0:
            return math.inf
        return self.eta_v_Pa_s / (3 * self.K1_Pa)


@dataclass
class LatticeSpec:
    """Preset values with any [lattice] key overriding them (LATTICE_PRESETS)."""
    preset: str
    nx: int
    ny: int
    dx0_mm: float               # first x-y cell at the jet axis, geometric growth outwards
    cells_z: dict[str, int]
    hy_growth: float            # ratio of the HY cells, see z_node_depths_m


@dataclass
class Jet:
    flux_nl_min: float = 20.0
    nozzle_diameter_mm: float = 2.0
    standoff_mm: float = 10.0
    rho_n_kg_m3: float = 1.293
    profile: str = "gaussian"
    width_mm: float = 1.0
    width_convention: str = "a"               # "a": exp(-(r/a)^2); "sigma": exp(-r^2/(2 s^2))
    follower: bool = False
    peak_pressure_Pa: float | None = None     # override of 0.5 rho (Q/A)^2

    def peak_pressure(self, flux_nl_min: float | None = None) -> float:
        """Stagnation pressure 0.5 rho (Q/A)^2 in Pa at flux_nl_min (default: the set point)."""
        q = (self.flux_nl_min if flux_nl_min is None else flux_nl_min) / 60000.0  # m3/s
        area = math.pi * (self.nozzle_diameter_mm * 1e-3) ** 2 / 4
        return 0.5 * self.rho_n_kg_m3 * (q / area) ** 2

    @property
    def peak_pressure_Pa_effective(self) -> float:
        """The override peak_pressure_Pa if set, else the pressure from the flux."""
        return self.peak_pressure() if self.peak_pressure_Pa is None else self.peak_pressure_Pa

    @property
    def a_m(self) -> float:
        """Width as the `a` of exp(-(r/a)^2), in m; a sigma width s converts as a = sqrt(2) s."""
        w = self.width_mm * 1e-3
        return math.sqrt(2.0) * w if self.width_convention == "sigma" else w


@dataclass
class Schedule:
    ramp_s: float = 9.1
    ramp_shape: str = "linear_flux"
    ramp_table: list[tuple[float, float]] | None = None  # (t_s, flux fraction) for "table"
    dwell_s: float = 1.0
    return_s: float = 14.0
    dt_ramp_s: float = 0.1
    dt_dwell_s: float = 0.001
    dt_return_s: float = 1.0
    return_growth: float = 1.0                # geometric growth of dt in the return; 1 = fixed
    dt_return_first_s: float | None = None    # None: the stepper's default (dt_dwell_s * 10)
    adaptive: bool = False
    adaptive_tol: float = 2e-3                # local error per step, relative to the peak deflection
    dt_min_s: float = 1e-4
    dt_max_s: float = 100.0

    @property
    def total_s(self) -> float:
        """End time of the protocol: ramp + dwell + return."""
        return self.ramp_s + self.dwell_s + self.return_s


@dataclass
class Probes:
    names: list[str]
    depth_mm: list[float]


@dataclass
class Outputs:
    directory: str = "outputs"
    snapshot_times_s: list[float] = field(default_factory=list)
    formats: list[str] = field(default_factory=lambda: ["csv", "json", "xdmf", "png"])
    fields_every: int = 0


@dataclass
class Solver:
    tolerance: float = 1e-6
    residual_floor_N: float = 1e-9
    max_iterations: int = 3000
    preconditioner: str = "auto"     # "auto": direct on the axisymmetric lattice, else multigrid
    multigrid_backend: str = "auto"      # taichi (device kernels), host (scipy), auto
    multigrid_sweeps: int = 0            # z-line Gauss-Seidel sweeps per level and side
                                         # (0: auto, 2 for one member above 40,000 dofs, else 4)
    dr_backend: str = "auto"             # device (Taichi kernels), host (numpy), auto
    check_every: int = 0                 # device loop: residual norms read every k its
                                         # (0: auto, 1 on the CPU, 4 on a GPU)
    adaptive_bounds: bool = True         # refine l_min / l_max from the iterates (section 6)
    arch: str = "cpu"
    precision: str = "f64"
    kinematics: str = "large"


@dataclass
class EffectSpec:
    kind: str
    params: dict[str, float]


@dataclass
class Scene:
    name: str
    source: str | None = field(compare=False)  # where it came from; not part of equality
    size_mm: tuple[float, float, float]
    layers: list[Layer]
    lattice: LatticeSpec
    jet: Jet
    schedule: Schedule
    probes: Probes
    outputs: Outputs
    solver: Solver
    effects: list[EffectSpec]
    geometry: str = "quarter"       # "quarter" (3-D box) | "axisymmetric" (ring lattice)

    @property
    def depth_m(self) -> float:
        """Total thickness of the layer stack."""
        return layer_bounds_mm([l.thickness_mm for l in self.layers])[-1] * 1e-3

    @property
    def layer_tops_m(self) -> list[float]:
        """Depth below the top surface of each layer's top, top to bottom (first 0)."""
        return [b * 1e-3 for b in layer_bounds_mm([l.thickness_mm for l in self.layers])[:-1]]

    def layer(self, name: str) -> Layer:
        return next(l for l in self.layers if l.name == name)


def layer_bounds_mm(thickness_mm) -> list[float]:
    """Depth of every layer interface below the top, top (0) to bottom, summed once here.

    Parameters
    ----------
    thickness_mm : sequence of float
        The layers' thicknesses, top to bottom.

    Returns
    -------
    list of float
        len(thickness_mm) + 1 depths (mm), first 0.
    """
    out = [0.0]
    for t in thickness_mm:
        out.append(out[-1] + t)
    return out


def _split(a: float, c: float, n: int, growth: float) -> list[float]:
    """n cells from a to c, geometric with ratio growth, smallest first; nodes after a, c exact."""
    if growth == 1.0:
        fracs = [k / n for k in range(1, n)]
    else:
        fracs = [(growth**k - 1) / (growth**n - 1) for k in range(1, n)]
    return [a + (c - a) * f for f in fracs] + [c]


def z_nodes_mm(thickness_mm, cells, hy_growth) -> list[float]:
    """The node depths of one vertical line (mm), by the rule of the module docstring.

    Parameters
    ----------
    thickness_mm : sequence of float
        The layers' thicknesses, top to bottom.
    cells : sequence of int
        Their cell counts (the last one even).
    hy_growth : float
        The geometric ratio of the last layer's upper half.

    Returns
    -------
    list of float
        Increasing depths, first 0, every interface exact.
    """
    bounds = layer_bounds_mm(thickness_mm)
    nodes = [0.0]
    last = len(cells) - 1
    for i, n in enumerate(cells):
        a, c = bounds[i], bounds[i + 1]
        if i < last:
            nodes += _split(a, c, n, 1.0)
        else:  # HY: upper half geometric from the DE-HY interface, lower half uniform,
            # so mid-HY is a node and the cell size does not jump back down there
            b = a + 0.5 * (c - a)
            nodes += _split(a, b, n // 2, hy_growth) + _split(b, c, n // 2, 1.0)
    return nodes


def z_node_depths_m(scene: Scene) -> np.ndarray:
    """Node depths below the top surface on every vertical line (m), increasing, first 0.

    The rule is in the module docstring; the lattice builds its z coordinates from this.

    Parameters
    ----------
    scene : Scene
        The scene (its layers' thicknesses and cells, lattice.hy_growth).

    Returns
    -------
    ndarray
    """
    layers = scene.layers
    nodes = z_nodes_mm([l.thickness_mm for l in layers], [l.cells for l in layers],
                       scene.lattice.hy_growth)
    return np.array(nodes) * 1e-3


def default_probes(names: list[str], thickness_mm) -> Probes:
    """The paper's seven probes, placed from the layer stack.

    top, mid of layer 1, interfaces 1|2 and 2|3, mid of 3, interface 3|4, mid of 4.

    Parameters
    ----------
    names : list of str
        The layer names, top to bottom (at least 4).
    thickness_mm : sequence of float
        Their thicknesses.

    Returns
    -------
    Probes
    """
    b = layer_bounds_mm(thickness_mm)
    mid = [b[i] + 0.5 * (b[i + 1] - b[i]) for i in range(len(thickness_mm))]
    n = names
    return Probes(
        names=[f"top_{n[0]}", f"mid_{n[0]}", f"{n[0]}_{n[1]}", f"{n[1]}_{n[2]}", f"mid_{n[2]}",
               f"{n[2]}_{n[3]}", f"mid_{n[3]}"],
        depth_mm=[b[0], mid[0], b[1], b[2], mid[2], b[3], mid[3]])
