"""One parameter set run on measurements: the model curves, the compare entries, and the
check of a fitted set on a finer lattice."""
from __future__ import annotations

import time

import numpy as np

from .. import compare as cmp
from ..forward import (as_measurements, loop_scene, measurement_sigma, protocol_groups,
                       sample_model, solve_members)
from ..measurements import Measurement
from ..scene import Scene
from .options import FIT_TOLERANCE, FitError
from .params import set_overrides
from .result import CheckRow, LatticeCheck, MeasurementFit


def measurement_fit(m: Measurement, scene: Scene, model, sigma, weight_source: str
                    ) -> MeasurementFit:
    """The compare entry of a model curve on a measurement.

    Parameters
    ----------
    m : Measurement
        The measurement.
    scene : Scene
        The scene that gave the curve (on the measurement's protocol).
    model : numpy.ndarray
        The model deflection (m) at the measurement's times.
    sigma : numpy.ndarray
        The measurement's sigma (m).
    weight_source : str
        Where sigma came from.

    Returns
    -------
    MeasurementFit
        With the metrics and the noise-or-structure test of the residual.
    """
    proto = m.protocol or scene.schedule
    met = cmp.metrics(m.time_s, m.deflection_m, model, proto, m.sigma_m)
    st = cmp.structure_test(m.deflection_m - model, m.time_s, cmp.phase_of(m.time_s, proto))
    return MeasurementFit(name=m.name, path=m.path, scene=scene, protocol=proto, t=m.time_s,
                          data=m.deflection_m, model=model, sigma=sigma,
                          weight_source=weight_source, metrics=met, structure=st,
                          spikes=m.spikes)


def predict_fits(groups, overrides: dict) -> list[MeasurementFit]:
    """Run one parameter set on groups of measurements.

    Parameters
    ----------
    groups : list of ProtocolGroup
        The measurements by protocol (`forward.protocol_groups`).
    overrides : dict
        The parameter set as scene overrides.

    Returns
    -------
    list of MeasurementFit
        One per measurement, in the groups' order.

    Raises
    ------
    FitError
        The model fails on a protocol.
    """
    from ..scene_overrides import apply_overrides
    out = []
    for g in groups:
        res = solve_members(g.scene, [overrides])[0]
        if res.status != "ok":
            raise FitError(f"the model fails on the protocol of {g.measurements[0].name}: "
                           f"{res.status}")
        for m in g.measurements:
            sig, src = measurement_sigma(m)
            out.append(measurement_fit(m, apply_overrides(g.scene, overrides),
                                       sample_model(res, m), sig, src))
    return out


def predict(scene: Scene, measurements, overrides: dict | None = None, *,
            lattice: str | None = None, tolerance: float | None = FIT_TOLERANCE,
            n_members: int = 1, quiet: bool = True) -> list[np.ndarray]:
    """The model deflection at each measurement's times, as the fit runs it.

    Parameters
    ----------
    scene : Scene
        The model.
    measurements : Measurement, CSV path or folder, or a list of them
        Each runs on its own protocol.
    overrides : dict, optional
        The parameter set; short names (HY.E_inf_MPa, all.E1_MPa) allowed.
    lattice : str, optional
        Lattice preset; default the scene's.
    tolerance : float, optional
        DR tolerance (at least this tight; `FIT_TOLERANCE`, as the fit's solves).
    n_members : int
        Build the Simulation with this many members, so that a later fit with
        n_members = 1 + n_free reuses its compiled kernels.
    quiet : bool
        No solver progress.

    Returns
    -------
    list of numpy.ndarray
        The deflection (m) per measurement.

    Raises
    ------
    FitError
        The model fails on a protocol.
    """
    ms = as_measurements(measurements)
    base = loop_scene(scene, lattice, tolerance)
    ov = set_overrides(base, overrides or {})
    by_id = {}
    for g in protocol_groups(base, ms):
        res = solve_members(g.scene, [ov] * max(1, n_members), quiet)[0]
        if res.status != "ok":
            raise FitError(f"the model fails on the protocol of {g.measurements[0].name}: "
                           f"{res.status}")
        for m in g.measurements:
            by_id[id(m)] = sample_model(res, m)
    return [by_id[id(m)] for m in ms]


def lattice_check(scene: Scene, measurements, overrides: dict, lattice: str,
                  finals: list[MeasurementFit], *,
                  tolerance: float | None = FIT_TOLERANCE) -> LatticeCheck:
    """The fitted set rerun on a finer lattice: how much of the misfit is discretisation.

    A fit lattice whose own error exceeds the misfit (or the noise) is flagged: the values
    then carry a lattice bias; refit on the finer lattice.

    Parameters
    ----------
    scene : Scene
        The model (before the fit's overrides).
    measurements : list of Measurement
        The fitted measurements (as the fit read and screened them).
    overrides : dict
        The fitted set as scene overrides.
    lattice : str
        The finer preset.
    finals : list of MeasurementFit
        The fitted curves on the fit lattice, one per measurement.
    tolerance : float, optional
        DR tolerance of the runs.

    Returns
    -------
    LatticeCheck
        One row per measurement and the lattice-bias warnings.
    """
    t0 = time.time()
    entries = predict_fits(protocol_groups(loop_scene(scene, lattice, tolerance), measurements),
                           overrides)
    rows, warn = [], []
    for e, f in zip(entries, finals):
        shift = e.model - f.model
        d_shift = float(np.sqrt(np.mean(shift ** 2)))
        peak = float(np.max(np.abs(f.model)))
        rows.append(CheckRow(name=e.name, rmse_m=e.metrics["rmse"],
                             rmse_fit_lattice_m=f.metrics["rmse"], model_shift_rms_m=d_shift,
                             max_deflection_change=float(np.max(np.abs(e.model))) / peak - 1.0
                             if peak > 0 else 0.0, noise_m=f.metrics["noise"]))
        if d_shift > max(f.metrics["rmse"], f.metrics["noise"]):
            warn.append(f"{e.name}: the {lattice} lattice moves the fitted curve by "
                        f"{d_shift * 1e6:.3g} um RMS, more than the misfit "
                        f"({f.metrics['rmse'] * 1e6:.3g} um): the fitted values carry a "
                        f"lattice bias; refit with --lattice {lattice}")
    return LatticeCheck(lattice=lattice, rows=rows, warnings=warn, wall_s=time.time() - t0)
