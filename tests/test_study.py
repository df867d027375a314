"""The quick version of the dwell study (tiny lattice, no open choices): the paper's
qualitative findings, the report and its figures. Dwells 0.1, 0.5 and 100 s of both subjects
with the full 3600 s return (adaptive), and the two in vivo protocols."""
from __future__ import annotations

import pytest

DWELLS = (0.1, 0.5, 100.0)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from taichi_skin.study import run_dwell_study
    out = tmp_path_factory.mktemp("dwell_study")
    return run_dwell_study(lattice="tiny", out=out, dwells=DWELLS, do_variants=False,
                           quiet=True), out


def test_young_independent_elderly_dependent(study):
    """Young: dwell-independent within 1 % once the dwell outlasts its tau_d = 0.15 s (0.5 s
    against 100 s). The 0.1 s dwell is shorter than tau_d: the lag of the Maxwell branch behind
    the steepening flux ramp (p ~ t^2) is not yet recovered, measured 1.1 % below the 100 s
    value on this lattice (0.6 % with a pressure ramp): within 2 %. Elderly (tau_d = 16.7 s):
    the 100 s dwell at least 10 % above the 0.1 s one."""
    res, _ = study
    y = {t: res["runs"][f"young_dwell_{t}"]["max_deflection_mm"] for t in ("0_1s", "0_5s", "100s")}
    e = [res["runs"][f"elderly_dwell_{t}"]["max_deflection_mm"] for t in ("0_1s", "100s")]
    assert abs(y["100s"] / y["0_5s"] - 1) < 0.01, y
    assert 0 <= y["100s"] / y["0_1s"] - 1 < 0.02, y
    assert e[1] >= 1.10 * e[0], e


def test_cycles_close_after_the_return(study):
    """3600 s of free return: the deflection is back below 1 % of its maximum."""
    res, _ = study
    for name, s in res["runs"].items():
        if "dwell" in name:
            assert s["cycle_gap"][s["top_probe"]] < 0.01, (name, s["cycle_gap"])


def test_report_and_figures(study):
    res, out = study
    text = (out / "report.md").read_text(encoding="utf-8")
    for words in ("Max deflection of the top centre", "Conclusion", "Pa*m", "1.038", "1.470"):
        assert words in text, words
    for f in ("fig3_loading.png", "fig7_deflection.png", "fig11_top_cycles.png"):
        assert (out / "figures" / f).stat().st_size > 10_000, f
    assert (out / "study.json").is_file()


def test_reuses_finished_runs(study):
    """A second call does not solve again: the runs on disk are reused."""
    from taichi_skin.study import run_dwell_study
    res, out = study
    again = run_dwell_study(lattice="tiny", out=out, dwells=DWELLS, do_variants=False,
                            quiet=True)
    assert again["wall_s"] < 0.5 * max(res["wall_s"], 1.0)
    assert again["runs"]["young_dwell_0_1s"]["max_deflection_mm"] == \
        res["runs"]["young_dwell_0_1s"]["max_deflection_mm"]


def test_best_width_interpolates():
    from taichi_skin.study import best_width
    # w = c a^0.8 through three widths: the interpolated a meets the target exactly
    w = {a: 1.0 * a ** 0.8 for a in (0.9, 1.0, 1.1)}
    assert best_width(w, 1.05 ** 0.8) == pytest.approx(1.05, rel=1e-12)
    assert best_width(w, 2.0) is None


def test_bad_dwell_one_line(capsys):
    from taichi_skin.cli import main
    rc = main(["study", "dwell", "--lattice", "tiny", "--dwells", "3", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "dwells" in err and "100" in err, err
