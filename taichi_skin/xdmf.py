"""Fields for ParaView: the lattice as a meshio mesh, the XDMF time series of the field
snapshots (fields.xdmf, its heavy data in fields.h5 when h5py is installed, else inline XML),
and on the ring lattice the same fields revolved over the quarter turn (fields_3d.xdmf)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .outdir import FIELDS, FIELDS_3D, tmp_path


def voigt_to_tensor9(cauchy6: np.ndarray) -> np.ndarray:
    """(n, 6) in the order xx, yy, zz, yz, xz, xy -> (n, 9) row-major full symmetric tensor.

    Parameters
    ----------
    cauchy6 : ndarray (n, 6)
        Voigt components.

    Returns
    -------
    ndarray (n, 9)
    """
    c = np.asarray(cauchy6, dtype=float)
    xx, yy, zz, yz, xz, xy = (c[:, i] for i in range(6))
    return np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1)


def cell_layer_ids(lattice: Any) -> np.ndarray:
    """Layer index of each cell (0 = top layer).

    ``lattice.cell_layer_id``, or, for a lattice that only has ``cell_layer`` per cell row k,
    that table read at each cell's k (the lowest node of a VTK hexahedron is its node 0; node
    id ``(i*(ny+1)+j)*(nz+1)+k``).

    Parameters
    ----------
    lattice : Lattice, RingLattice or alike
        The lattice (read duck-typed).

    Returns
    -------
    ndarray (n_cells,) of int32
    """
    ids = getattr(lattice, "cell_layer_id", None)
    if ids is not None:
        return np.asarray(ids, dtype=np.int32)
    rows = getattr(lattice, "cell_layer", None)
    hexes = np.asarray(lattice.hexes, dtype=np.int64)
    if rows is None:
        return np.zeros(len(hexes), dtype=np.int32)
    nz = len(np.asarray(lattice.z_m)) - 1
    return np.asarray(rows, dtype=np.int32)[hexes[:, 0] % (nz + 1)]


def cell_type(lattice: Any) -> str:
    """The meshio cell type of the lattice's cells: "hexahedron" or (ring lattice) "quad".

    Parameters
    ----------
    lattice : Lattice, RingLattice or alike
        The lattice.

    Returns
    -------
    str
    """
    return getattr(lattice, "cell_type", "hexahedron")


def lattice_to_meshio(lattice: Any):
    """The lattice as a ``meshio.Mesh`` of its cells (hexahedra, or the ring lattice's r-z
    quads), with ``layer_id`` cell data.

    Parameters
    ----------
    lattice : Lattice, RingLattice or alike
        The lattice (points, hexes, cell layers).

    Returns
    -------
    meshio.Mesh
    """
    import meshio

    points = np.asarray(lattice.points, dtype=float)
    hexes = np.asarray(lattice.hexes, dtype=np.int64)
    layer = cell_layer_ids(lattice)
    return meshio.Mesh(points, [(cell_type(lattice), hexes)], cell_data={"layer_id": [layer]})


REVOLVE_SEGMENTS = 12                      # hexahedra over the quarter turn of fields_3d.xdmf


def revolved_mesh(lattice: Any, segments: int = REVOLVE_SEGMENTS):
    """The ring lattice revolved over 0 <= theta <= pi/2; the axis nodes repeat (degenerate,
    wedge-like cells).

    Parameters
    ----------
    lattice : RingLattice
        The ring lattice.
    segments : int
        Hexahedra over the quarter turn.

    Returns
    -------
    points : ndarray (n_theta * n_nodes, 3)
    hexahedra : ndarray (segments * n_cells, 8)
    theta : ndarray (segments + 1,)
    """
    pts = np.asarray(lattice.points, dtype=float)
    quads = np.asarray(lattice.hexes, dtype=np.int64)
    th = np.linspace(0.0, 0.5 * np.pi, segments + 1)
    n = len(pts)
    P = np.concatenate([np.stack([pts[:, 0] * np.cos(t), pts[:, 0] * np.sin(t), pts[:, 2]], 1)
                        for t in th])
    # VTK hexahedron: bottom face (z low) counter-clockwise, then the top face
    a, b, c, d = (quads[:, i] for i in range(4))       # (r,z) (r+,z) (r+,z+) (r,z+)
    hexes = [np.stack([a + s * n, b + s * n, b + (s + 1) * n, a + (s + 1) * n,
                       d + s * n, c + s * n, c + (s + 1) * n, d + (s + 1) * n], 1)
             for s in range(segments)]
    return P, np.concatenate(hexes), th


def revolve_fields(lattice: Any, u: np.ndarray, c6: np.ndarray, th: np.ndarray):
    """Nodal displacement (u_r, 0, u_z) and cell Cauchy stress in (r, theta, z) (Voigt rr,
    tt, zz, tz, rz, rt) on the revolved mesh: x-y components at each theta (cells at their
    mid-angle).

    Parameters
    ----------
    lattice : RingLattice
        The ring lattice.
    u : ndarray (n_nodes, 3)
        The displacement (m).
    c6 : ndarray (n_cells, 6)
        The Cauchy stress (Pa).
    th : ndarray
        revolved_mesh's angles.

    Returns
    -------
    u : ndarray (n_theta * n_nodes, 3)
    stress : ndarray (segments * n_cells, 6)
    """
    ux = np.concatenate([np.stack([u[:, 0] * np.cos(t), u[:, 0] * np.sin(t), u[:, 2]], 1)
                         for t in th])
    out = []
    for t in 0.5 * (th[1:] + th[:-1]):
        c, s = np.cos(t), np.sin(t)
        rr, tt, zz, rz = c6[:, 0], c6[:, 1], c6[:, 2], c6[:, 4]
        out.append(np.stack([c * c * rr + s * s * tt, s * s * rr + c * c * tt, zz,
                             s * rz, c * rz, c * s * (rr - tt)], 1))
    return ux, np.concatenate(out)


def series_writer_class():
    """meshio's XDMF TimeSeriesWriter, with its .h5 beside the .xdmf (meshio puts it in the
    current directory) and a ``flush()`` that rewrites the XML so the file is readable at any
    time, not only after ``__exit__``."""
    import meshio
    from meshio.xdmf import time_series as _ts

    write_xml = _ts.write_xml          # the serializer meshio itself uses at __exit__

    class _SeriesWriter(meshio.xdmf.TimeSeriesWriter):
        def __enter__(self):
            if self.data_format == "HDF":
                import h5py

                self.h5_filename = str(self.filename.with_suffix(".h5"))
                self.h5_file = h5py.File(self.h5_filename, "w")
            return self

        def flush(self):
            if self.data_format == "HDF":
                self.h5_file.flush()
            tmp = tmp_path(self.filename)
            write_xml(tmp, self.xdmf_file)
            os.replace(tmp, self.filename)

        def __exit__(self, *_):
            self.flush()
            if self.data_format == "HDF":
                self.h5_file.close()

    return _SeriesWriter


def have_h5py() -> bool:
    """Whether h5py imports (XDMF heavy data in fields.h5, else inline XML)."""
    try:
        import h5py  # noqa: F401
    except Exception:
        return False
    return True


class FieldSeries:
    """The XDMF series of one run's field snapshots, opened at the first, flushed after each
    (readable at any time, not only after close)."""

    def __init__(self, outdir, lattice, data_format: str):
        self.outdir, self.lattice, self.data_format = Path(outdir), lattice, data_format
        self._series = self._series3d = None
        self._theta = None

    def write(self, t: float, u: np.ndarray, c6: np.ndarray, mean: np.ndarray) -> None:
        """One snapshot: u (n_nodes, 3) m, Cauchy c6 (n_cells, 6) Pa, its mean stress."""
        if self._series is None:
            cls = series_writer_class()
            self._series = cls(self.outdir / FIELDS, data_format=self.data_format)
            self._series.__enter__()
            self._series.write_points_cells(np.asarray(self.lattice.points, dtype=float),
                                            [(cell_type(self.lattice),
                                              np.asarray(self.lattice.hexes, dtype=np.int64))])
        layer = cell_layer_ids(self.lattice)
        if getattr(self.lattice, "geometry", "quarter") == "axisymmetric":
            self._write_3d(t, u, c6, layer)
        self._series.write_data(
            t,
            point_data={"displacement_m": u},
            cell_data={"cauchy_Pa": [voigt_to_tensor9(c6)], "sigma_zz_Pa": [c6[:, 2].copy()],
                       "mean_stress_Pa": [mean], "layer_id": [layer]},
        )
        self._series.flush()

    def _write_3d(self, t, u, c6, layer):
        """The ring lattice's snapshot revolved over the quarter turn (fields_3d.xdmf)."""
        if self._series3d is None:
            P, H, self._theta = revolved_mesh(self.lattice)
            self._series3d = series_writer_class()(self.outdir / FIELDS_3D,
                                                   data_format=self.data_format)
            self._series3d.__enter__()
            self._series3d.write_points_cells(P, [("hexahedron", H)])
        ux, s6 = revolve_fields(self.lattice, u, c6, self._theta)
        seg = len(self._theta) - 1
        self._series3d.write_data(t, point_data={"displacement_m": ux},
                                  cell_data={"cauchy_Pa": [voigt_to_tensor9(s6)],
                                             "sigma_zz_Pa": [s6[:, 2].copy()],
                                             "layer_id": [np.tile(layer, seg)]})
        self._series3d.flush()

    def close(self) -> list[str]:
        """Close both series; returns what went wrong, one line each (empty when nothing)."""
        errors = []
        for name in ("_series", "_series3d"):
            try:
                if getattr(self, name) is not None:
                    getattr(self, name).__exit__(None, None, None)
            except Exception as e:  # pragma: no cover
                errors.append(f"xdmf: {e}")
            setattr(self, name, None)
        return errors
