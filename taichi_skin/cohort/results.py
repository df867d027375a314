"""What one cohort row found, as typed records: the stage between the row's run (a worker)
and the cohort's table and report. Each record goes to and from JSON (row.json)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

ROW_OK = "ok"
ROW_FAILED = "failed"


def _typed(cls, d: dict):
    """cls(**d) with the JSON's null (a NaN or inf when written) back as NaN in float fields."""
    kw = {}
    for f in fields(cls):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = math.nan if v is None and f.type == "float" else v
    return cls(**kw)


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter: its value and standard error, in `unit`."""
    name: str
    value: float
    std_error: float
    unit: str
    at_bound: str = ""                 # "" | "lower" | "upper"


@dataclass(frozen=True)
class CurveFit:
    """The model against one measurement: misfit, noise and the noise-or-structure verdict."""
    measurement: str
    rmse_m: float
    noise_m: float
    e_rel: float
    verdict: str
    stage: str                         # "compare" (the scene as given) | "fit" (fitted)


@dataclass(frozen=True)
class Diagnosis:
    """The diagnosis of a row: its code, the effect named and that effect's parameters."""
    code: str                          # no_effect_needed | missing_physics | unexplained | ...
    effect: str | None
    effect_values: dict = field(default_factory=dict)   # {param (unit in name): value}
    complete: bool | None = None
    text: str = ""


def _float(v) -> float:
    return math.nan if v is None else float(v)


@dataclass(frozen=True)
class RowSummary:
    """Every result of a row: compare curves, the fit's estimates and curves, the diagnosis."""
    compare: tuple = ()                # CurveFit, stage "compare"
    estimates: tuple = ()              # Estimate
    fit: tuple = ()                    # CurveFit, stage "fit"
    fit_verdict: str = ""
    reduced_chi2: float = math.nan
    diagnosis: Diagnosis | None = None
    wall_s: dict = field(default_factory=dict)   # {task: seconds}

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "RowSummary":
        diag = d.get("diagnosis")
        return cls(compare=tuple(_typed(CurveFit, c) for c in d.get("compare", ())),
                   estimates=tuple(_typed(Estimate, e) for e in d.get("estimates", ())),
                   fit=tuple(_typed(CurveFit, c) for c in d.get("fit", ())),
                   fit_verdict=d.get("fit_verdict", ""),
                   reduced_chi2=_float(d.get("reduced_chi2")),
                   diagnosis=Diagnosis(**diag) if diag else None,
                   wall_s=dict(d.get("wall_s", {})))


@dataclass(frozen=True)
class RowRecord:
    """A row's row.json: who and what, its content key, how it ended and what it found."""
    row_id: str
    subject: str
    groups: dict
    key: str                           # content hash of scene, data and options
    status: str                        # ROW_OK | ROW_FAILED
    message: str                       # one line ("" when ok)
    tasks: tuple
    data: tuple                        # measurement names
    summary: RowSummary | None
    worker: str = ""                   # where it ran (address, pid)
    wall_s: float = 0.0

    def to_json(self) -> dict:
        d = asdict(self)
        d["summary"] = self.summary.to_json() if self.summary else None
        return d

    @classmethod
    def from_json(cls, d: dict) -> "RowRecord":
        s = d.get("summary")
        return cls(row_id=d["row_id"], subject=d["subject"], groups=dict(d["groups"]),
                   key=d["key"], status=d["status"], message=d.get("message", ""),
                   tasks=tuple(d.get("tasks", ())), data=tuple(d.get("data", ())),
                   summary=RowSummary.from_json(s) if s else None,
                   worker=d.get("worker", ""), wall_s=float(d.get("wall_s", 0.0)))
