"""Fast checks of part (f) of studies/verification.py (docs/verification.md (f)):

- felupe's axisymmetric model of a ring lattice (FieldAxisymmetric, our Hencky law and mean
  dilatation weighted by 2 pi R, the dead load times 2 pi) against ours on axi_tiny, large
  strain, relaxed young set at 7277 Pa: centre deflections equal to 1e-6 (measured ~1e-9);
- the doc writer of --only f replaces section (f) only.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

import verification as V  # noqa: E402


def test_felupe_axisymmetric_matches_ours_on_the_ring_lattice(taichi_runtime):
    pytest.importorskip("felupe")
    mem = {"young": V.subject_moduli("young", relaxed=True)}
    sim, ours, _ = V.ours_static("axi_tiny", mem, "large", V.P0, 1)
    peer = V.felupe_solve(sim.lattice, V.YOUNG["E"], V.P0, "hencky", nsteps=1, tol=V.F_FELUPE_TOL)
    w_o, w_p = ours["young"]["deflection_m"], peer["deflection_m"]
    assert w_p > 0 and abs(w_o / w_p - 1.0) < 1e-6, (w_o, w_p)


def test_splice_replaces_only_section_f():
    text = "# T\n\n## (a) A\n\naaa\n\n## (f) The axisymmetric lattice\n\nold\n\n## Findings\n\n- n\n"
    out = V.splice_section(text, V.F_HEADER, [V.F_HEADER + "\n", "new\n"])
    assert "old" not in out and "new" in out and "aaa" in out and out.endswith("- n\n")
    assert out.index("new") < out.index("## Findings")
    out2 = V.splice_section("# T\n\n## (e) E\n\neee\n", V.F_HEADER, [V.F_HEADER + "\n", "new\n"])
    assert out2.index("eee") < out2.index("new")
