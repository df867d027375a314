"""Cohort engine benchmark: rows per hour with 1 and 2 Dask workers, and the engine's overhead
per row against a plain loop of the same fits in one process (figures printed; docs/cohort.md).

N synthetic subjects (young set 5 with HY.E_inf, E1, eta_d spread by +-15 %, 0.5 um noise, 50
Hz) on a short fixed-step protocol (2 s ramp, 1 s dwell, 3 s return); each row fits
HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s (max 10 evaluations, no lattice check). Three runs,
each from a fresh process state (compiles included, as a user's run has them):

- plain loop: one process, one Taichi thread, `fit.fit` row after row (with its output folder);
- `run_cohort` with 1 worker and with 2 workers (embedded LocalCluster, fresh output folders);
- a scaling check: the same 4 fits on each of 1, then 2, workers at once (the warm fit's wall
  time per worker, and CPU time over wall: 1.0 is one thread).
The end-to-end figures include each worker's start and first compile; "warm" ones leave each
worker's first row out. On a shared machine, read the load averages printed with them.

    python benchmarks/bench_cohort.py [--rows 8] [--lattice axi_tiny] [--out outputs/bench_cohort]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"
RAMP, DWELL, RETURN = 2.0, 1.0, 3.0
SHORT = {"schedule.ramp_s": RAMP, "schedule.dwell_s": DWELL, "schedule.return_s": RETURN,
         "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2, "schedule.dt_dwell_s": 0.25,
         "schedule.return_growth": 1.35, "schedule.dt_return_first_s": 0.01}
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
LAYERS = ("SC", "VE", "DE", "HY")


def make_data(out: Path, n: int, lattice: str) -> list[Path]:
    from taichi_skin.forward import solve_members
    from taichi_skin.curves import synth_noise
    from taichi_skin.measurements import write_measurement
    from taichi_skin.scene import load_scene
    rng = np.random.default_rng(7)
    scene = load_scene(YOUNG, {**SHORT, "lattice.preset": lattice, "solver.tolerance": 1e-8})
    members = []
    for _ in range(n):
        f = rng.uniform(0.85, 1.15, 3)
        ov = {"layers.HY.E_inf_MPa": 0.002 * f[0]}
        ov.update({f"layers.{lay}.E1_MPa": 2.9e-3 * f[1] for lay in LAYERS})
        ov.update({f"layers.{lay}.eta_d_MPa_s": 3e-4 * f[2] for lay in LAYERS})
        members.append(ov)
    t = np.round(np.arange(0.0, RAMP + DWELL + RETURN + 1e-9, 0.02), 10)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, run in enumerate(solve_members(scene, members)):
        u = synth_noise(run.deflection_at(t), t, 0.5, seed=k)
        paths.append(write_measurement(out / f"S{k:03d}.csv", t, u, meta={
            "subject": f"S{k:03d}", "ramp_s": RAMP, "dwell_s": DWELL, "return_s": RETURN,
            "flux_nl_min": 20.0}))
    return paths


def manifest(path: Path, data: list[Path], lattice: str) -> Path:
    sets = ", ".join(f'"{k}" = {str(v).lower() if isinstance(v, bool) else v}'
                     for k, v in SHORT.items())
    rows = "\n".join(f'  {{ subject = "{p.stem}", band = "{"a" if k % 2 else "b"}", '
                     f'data = "{p}" }},' for k, p in enumerate(data))
    path.write_text(f'name = "bench"\ngroups = ["band"]\nrows = [\n{rows}\n]\n\n[defaults]\n'
                    f'scene = "{YOUNG}"\nlattice = "{lattice}"\nset = {{ {sets} }}\n'
                    f'do = "fit"\nfree = {FREE}\nfit = {{ max_iter = 10 }}\n', encoding="utf-8")
    return path


def plain_loop(man: Path, out: Path) -> tuple[float, list]:
    """The rows' fits one after the other in this process (one Taichi thread): the total and
    each row's wall time."""
    from taichi_skin.cohort import read_manifest
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.scene import load_scene
    from taichi_skin.solver import runtime
    t0 = time.time()
    runtime.init("cpu", "f64", threads=1)
    walls = []
    for r in read_manifest(man).rows:
        t1 = time.time()
        fit(load_scene(r.scene, dict(r.overrides)), list(r.data), list(r.free),
            out=out / r.row_id, options=FitOptions(max_iter=r.fit.max_iter))
        walls.append(time.time() - t1)
    return time.time() - t0, walls


def fits_on_a_worker(manifest_path: str, n: int) -> list:
    """A worker's task of the scaling check: the first n rows' fits, (wall s, CPU s) each."""
    from taichi_skin.cohort import read_manifest
    from taichi_skin.cohort.engine import worker_setup
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.scene import load_scene
    worker_setup()
    out = []
    for r in read_manifest(manifest_path).rows[:n]:
        t0, c0 = time.time(), time.process_time()
        fit(load_scene(r.scene, dict(r.overrides)), list(r.data), list(r.free),
            options=FitOptions(max_iter=r.fit.max_iter))
        out.append((time.time() - t0, time.process_time() - c0))
    return out


def scaling(man: Path, n: int = 4) -> dict:
    """The same n fits on each of 1, then 2, workers at once (an embedded cluster each): the
    mean warm fit (after the first) per worker and its CPU time over wall (1: one thread)."""
    from taichi_skin.cohort.engine import Engine, EngineOptions
    out = {}
    for w in (1, 2):
        with Engine(EngineOptions(workers=w)) as eng:
            futs = [eng.client.submit(fits_on_a_worker, str(man), n, pure=False)
                    for _ in range(w)]
            res = [f.result() for f in futs]
        warm = [x for r in res for x in r[1:]]
        out[w] = {"warm_fit_s": float(np.mean([a for a, _ in warm])),
                  "cpu_over_wall": float(sum(b for _, b in warm) / sum(a for a, _ in warm))}
    return out


def warm_rate(rows_dir: Path) -> tuple[float, float]:
    """(rows per hour once every worker has run its first row, mean row wall on a warm worker):
    the rows that end after the last worker's first one, over the time they took."""
    recs = []
    for p in rows_dir.glob("*/row.json"):
        r = json.loads(p.read_text(encoding="utf-8"))
        recs.append((p.stat().st_mtime, r["worker"], r["wall_s"]))
    recs.sort()
    first: dict[str, float] = {}
    for t, w, _ in recs:
        first.setdefault(w, t)
    t0 = max(first.values())
    warm = [(t, wall) for t, w, wall in recs if t > t0 and first[w] != t]
    if not warm:
        return float("nan"), float("nan")
    return 3600 * len(warm) / (warm[-1][0] - t0), float(np.mean([w for _, w in warm]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--lattice", default="axi_tiny")
    ap.add_argument("--out", default="outputs/bench_cohort")
    ap.add_argument("--plain-loop", metavar="MANIFEST", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    if args.plain_loop:                  # the child process of the plain loop
        total, walls = plain_loop(Path(args.plain_loop), out / "plain")
        print(json.dumps({"plain_s": total, "walls": walls}))
        return
    from taichi_skin.cohort import CohortOptions, run_cohort
    load0 = os.getloadavg()[0]
    data = make_data(out / "data", args.rows, args.lattice)
    man = manifest(out / "bench.toml", data, args.lattice)
    env = {**os.environ, "TAICHI_SKIN_THREADS": "1", "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    shutil.rmtree(out / "plain", ignore_errors=True)
    child = subprocess.run([sys.executable, __file__, "--plain-loop", str(man), "--out",
                            str(out)], env=env, capture_output=True, text=True)
    if child.returncode:
        raise SystemExit(f"the plain loop failed:\n{child.stderr[-3000:]}")
    got = json.loads(child.stdout.strip().splitlines()[-1])
    plain, plain_warm = got["plain_s"], float(np.mean(got["walls"][1:]))
    walls, warm = {}, {}
    for w in (1, 2):
        shutil.rmtree(out / f"w{w}", ignore_errors=True)
        t0 = time.time()
        res = run_cohort(man, CohortOptions(out=out / f"w{w}", workers=w, quiet=True))
        walls[w] = time.time() - t0
        assert res.ok, res.failed
        warm[w] = warm_rate(out / f"w{w}" / "rows")
    sc = scaling(man)
    n = args.rows
    fig = {"scaling": sc, "rows": n, "lattice": args.lattice, "plain_loop_s": plain,
           "workers_1_s": walls[1], "workers_2_s": walls[2],
           "rows_per_hour_plain": 3600 * n / plain, "rows_per_hour_1": 3600 * n / walls[1],
           "rows_per_hour_2": 3600 * n / walls[2], "speedup_2_over_1": walls[1] / walls[2],
           "overhead_per_row_s": (walls[1] - plain) / n, "cpus": os.cpu_count(),
           "warm_row_wall_plain_s": plain_warm, "warm_rows_per_hour_plain": 3600 / plain_warm,
           "warm_overhead_per_row_s": warm[1][1] - plain_warm,
           "warm_rows_per_hour_1": warm[1][0], "warm_rows_per_hour_2": warm[2][0],
           "warm_row_wall_1_s": warm[1][1], "warm_row_wall_2_s": warm[2][1],
           "load_average_1min_at_start": load0,
           "load_average_1min_at_end": os.getloadavg()[0]}
    (out / "bench.json").write_text(json.dumps(fig, indent=2) + "\n", encoding="utf-8")
    print(f"{n} rows ({args.lattice}, 3-parameter fits): plain loop {plain:.1f} s "
          f"({fig['rows_per_hour_plain']:.0f} rows/h); 1 worker {walls[1]:.1f} s "
          f"({fig['rows_per_hour_1']:.0f} rows/h); 2 workers {walls[2]:.1f} s "
          f"({fig['rows_per_hour_2']:.0f} rows/h, x{fig['speedup_2_over_1']:.2f}); engine "
          f"overhead {fig['overhead_per_row_s']:+.2f} s per row; warm (after each worker's "
          f"first row): plain {plain_warm:.1f} s a row, "
          f"{warm[1][0]:.0f} rows/h (1), {warm[2][0]:.0f} rows/h (2), a row "
          f"{warm[1][1]:.1f} s (1) and {warm[2][1]:.1f} s (2); load average {load0:.1f} "
          f"at the start, {fig['load_average_1min_at_end']:.1f} at the end, {os.cpu_count()} "
          f"cores; scaling check, 4 fits on each worker at once: a warm fit "
          f"{sc[1]['warm_fit_s']:.2f} s on 1 worker, {sc[2]['warm_fit_s']:.2f} s on each of 2 "
          f"(CPU/wall {sc[1]['cpu_over_wall']:.2f}, {sc[2]['cpu_over_wall']:.2f})")


if __name__ == "__main__":
    main()
