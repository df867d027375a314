"""The cohort's one door to the measurement loop: compare, fit and diagnose are called here
and nowhere else in the package's cohort code, so that a change of their signatures is met
in this module alone. Each call turns the loop's result into the cohort's typed records
(results.py) and writes the loop's own output folder under `out`."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from .manifest import DiagnoseSettings, FitSettings
from .results import CurveFit, Diagnosis, Estimate


@dataclass(frozen=True)
class FitOutcome:
    """A row's fit: the estimates, the fitted curves, the verdict and the fitted scene."""
    estimates: tuple
    curves: tuple
    verdict: str
    reduced_chi2: float
    fitted_scene: object              # the Scene with the fitted values (diagnose's input)


def _curve(name, met: dict, st: dict, stage: str) -> CurveFit:
    return CurveFit(measurement=name, rmse_m=float(met["rmse"]), noise_m=float(met["noise"]),
                    e_rel=float(met["e_rel"]), verdict=str(st["verdict"]), stage=stage)


def compare_curves(scene, measurements, out: Path) -> tuple:
    """The scene as given, on each measurement's own protocol (as `taichi-skin compare`):
    misfit, noise, verdict; overlay.png, residual.png and metrics under out/<measurement>/.

    Parameters
    ----------
    scene : Scene
    measurements : list of Measurement
    out : Path
        The folder of the per-measurement outputs.

    Returns
    -------
    tuple of CurveFit
    """
    from .. import compare as cmp
    from ..fit import predict
    models = predict(scene, measurements, tolerance=None)
    curves = []
    for m, u in zip(measurements, models):
        proto = m.protocol or scene.schedule
        met = cmp.metrics(m.time_s, m.deflection_m, u, proto, m.sigma_m)
        st = cmp.structure_test(m.deflection_m - u, m.time_s, cmp.phase_of(m.time_s, proto))
        cmp.plot_compare(out / m.name, m.time_s, m.deflection_m, u, proto,
                         f"{scene.name} vs {m.name}", m.sigma_m, m.spikes)
        cmp.write_metrics(out / m.name, met, st)
        curves.append(_curve(m.name, met, st, "compare"))
    return tuple(curves)


def fit_curves(scene, measurements, free, settings: FitSettings, out: Path) -> FitOutcome:
    """fit.fit of `free` on the measurements jointly, its folder written to `out`.

    Parameters
    ----------
    scene : Scene
    measurements : list of Measurement
    free : sequence of str
    settings : FitSettings
    out : Path

    Returns
    -------
    FitOutcome
    """
    from ..fit import FitOptions, fit
    options = FitOptions(max_iter=settings.max_iter, quiet=True,
                         check_lattice=settings.check_lattice,
                         jacobian_lattice=settings.jacobian_lattice)
    res = fit(scene, measurements, list(free), start=dict(settings.start) or None,
              bounds=dict(settings.bounds) or None, out=out, options=options)
    est = tuple(Estimate(name=p.name, value=float(res.values[p.name]),
                         std_error=float(res.std_error[p.name]), unit=p.unit,
                         at_bound=res.at_bound[p.name]) for p in res.params)
    curves = tuple(_curve(e.name, e.metrics, e.structure, "fit") for e in res.per_measurement)
    return FitOutcome(estimates=est, curves=curves, verdict=res.verdict,
                      reduced_chi2=float(res.reduced_chi2), fitted_scene=res.scene)


def diagnose_curves(scene_fitted, measurements, free, settings: DiagnoseSettings,
                    out: Path) -> Diagnosis:
    """diagnose.diagnose of a fitted scene on the measurements, its report written to `out`.

    Parameters
    ----------
    scene_fitted : Scene
        The fitted base model (the row's fit, or its scene when the row does not fit).
    measurements : list of Measurement
    free : sequence of str
    settings : DiagnoseSettings
    out : Path

    Returns
    -------
    Diagnosis
        The code, the effect named (None unless missing physics) and its parameter values.
    """
    from ..diagnose import DiagnoseOptions, diagnose
    options = DiagnoseOptions(
        candidates=list(settings.candidates) if settings.candidates else None,
        top=settings.top, confirm_mode=settings.confirm, floor=settings.floor,
        max_iter=settings.max_iter, quiet=True, jacobian_lattice=settings.jacobian_lattice)
    res = diagnose(scene_fitted, measurements, list(free), options=options, out=out)
    values = {}
    if res.winner:
        entry = next((c for c in res.confirmations if c.kind == res.winner
                      and c.status == "ok"), None)
        if entry is not None:
            values = {k: float(v) for k, v in entry.values.items()
                      if isinstance(v, (int, float)) and math.isfinite(v)}
    return Diagnosis(code=res.code, effect=res.winner, effect_values=values,
                     complete=res.complete, text=" ".join(res.verdict.split()))
