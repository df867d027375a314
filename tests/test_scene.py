"""Scene files: every shipped scene loads, round-trips, and every malformed scene fails clearly."""
import math
from pathlib import Path

import numpy as np
import pytest

from taichi_skin.lattice_presets import LATTICE_PRESETS
from taichi_skin.scene import load_scene
from taichi_skin.scene_checks import scene_from_dict
from taichi_skin.scene_schema import SceneError, z_node_depths_m
from taichi_skin.scene_toml import scene_to_toml

SCENES = Path(__file__).resolve().parents[1] / "scenes"
PRESETS = SCENES / "presets"
YOUNG = PRESETS / "young.toml"
COHORTS = SCENES / "cohort"                 # cohort manifests (docs/cohort.md), not scenes
SCENE_FILES = sorted(p for p in SCENES.rglob("*.toml")
                     if PRESETS not in p.parents and COHORTS not in p.parents)
PAPER_DEPTHS_MM = [0.0, 0.005, 0.01, 0.11, 0.61, 1.11, 6.11]
PAPER_NAMES = ["top_SC", "mid_SC", "SC_VE", "VE_DE", "mid_DE", "DE_HY", "mid_HY"]


def _write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_twelve_scenes_are_there():
    names = {p.stem for p in SCENE_FILES}
    for who in ("young", "elderly"):
        assert f"{who}_in_vivo" in names
        for d in ("0_1", "0_5", "1", "2", "100"):
            assert f"{who}_dwell_{d}s" in names


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_scene_loads_and_round_trips(path, tmp_path):
    scene = load_scene(path)
    assert scene.name == path.stem
    assert path.read_text().startswith("#")  # each scene says what it is
    text = scene_to_toml(scene)
    assert "extends" not in text
    again = load_scene(_write(tmp_path, text))
    assert again == scene


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_protocols(path):
    s = load_scene(path).schedule
    assert s.ramp_s == 9.1
    if "in_vivo" in path.stem:
        assert (s.dwell_s, s.return_s, s.adaptive) == (1.0, 14.0, True)   # adaptive by default
    else:  # a 3600 s return is never fixed-step
        assert (s.return_s, s.dt_ramp_s, s.dt_dwell_s, s.dt_return_s) == (3600.0, 0.1, 0.001, 1.0)
        assert s.adaptive


def test_round_trip_of_unusual_values(tmp_path):
    text = f"""extends = "{YOUNG}"
name = "odd"
[material]
eta_v_MPa_s = inf
[layers.HY]
eta_v_MPa_s = "tau_d"
[lattice]
preset = "custom"
nx = 6
ny = 5
dx0_mm = 0.5
cells_z = {{ SC = 2, VE = 1, DE = 2, HY = 4 }}
[jet]
peak_pressure_Pa = 7277
width_convention = "sigma"
width_mm = 0.7071
[schedule]
ramp_shape = "table"
ramp_table = [[0, 0], [4.0, 0.5], [9.1, 1]]
return_growth = 1.2
dt_return_first_s = 0.01
[outputs]
snapshot_times_s = [9.1, 10]
formats = ["csv"]
[[effects]]
kind = "second_maxwell"
E2_MPa = 1e-3
tau2_s = 30
[[effects]]
kind = "my_effect.py:Thing"
"""
    # effects are resolved at load time: the user file must be there
    _write(tmp_path, "from taichi_skin.effects import Effect\n\n\nclass Thing(Effect):\n"
           '    name = "thing"\n    hook = "measurement"\n', "my_effect.py")
    scene = load_scene(_write(tmp_path, text))
    assert scene.layer("SC").eta_v_MPa_s == math.inf and scene.layer("HY").eta_v_MPa_s is None
    assert scene.layer("SC").tau_v_s == math.inf
    assert scene.layer("HY").tau_v_s == pytest.approx(0.15)
    assert scene.schedule.ramp_table == [(0.0, 0.0), (4.0, 0.5), (9.1, 1.0)]
    assert scene.effects[0].params == {"E2_MPa": 1e-3, "tau2_s": 30.0}
    assert scene.lattice.ny == 5
    again = load_scene(_write(tmp_path, scene_to_toml(scene), "again.toml"))
    assert again == scene


def test_overrides():
    over = {"layers.HY.E_inf_MPa": 0.003, "material.eta_d_MPa_s": 1e-3, "lattice.preset": "tiny",
            "schedule.dwell_s": 100.0, "lattice.cells_z.HY": 6, "jet.peak_pressure_Pa": 7277.0}
    s = load_scene(SCENES / "young_dwell_1s.toml", over)
    assert s.layer("HY").E_inf_MPa == 0.003 and s.layer("DE").E_inf_MPa == 0.038
    assert all(l.eta_d_MPa_s == 1e-3 for l in s.layers)
    assert (s.lattice.preset, s.lattice.nx, s.lattice.dx0_mm) == ("tiny", 4, 1.0)
    assert s.layer("HY").cells == 6 and s.layer("DE").cells == 2
    assert s.schedule.dwell_s == 100.0
    assert s.jet.peak_pressure_Pa_effective == 7277.0
    # None deletes a key, so the default comes back
    s = load_scene(SCENES / "young_dwell_1s.toml", {"schedule.adaptive": None})
    assert s.schedule.adaptive is False


def test_override_errors_name_the_key():
    with pytest.raises(SceneError, match=r"jet\.flux_nl_min\.x"):
        load_scene(SCENES / "young_in_vivo.toml", {"jet.flux_nl_min.x": 1.0})
    with pytest.raises(SceneError, match=r"jet\.fluxx"):
        load_scene(SCENES / "young_in_vivo.toml", {"jet.fluxx": 1.0})


def test_dict_scene_and_default_name():
    raw = {"extends": str(YOUNG), "name": "from_dict", "lattice": {"preset": "tiny"}}
    s = load_scene(raw)
    assert s.name == "from_dict" and s.source is None
    assert load_scene(YOUNG).name == "young"  # a file without name is named after it
    with pytest.raises(SceneError, match="extends"):
        scene_from_dict(raw, None)


def test_derived_values():
    young = load_scene(SCENES / "young_in_vivo.toml")
    elderly = load_scene(SCENES / "elderly_in_vivo.toml")
    # 0.5 rho (Q/A)^2 is 7278.24 Pa; the paper rounds it to 7277 Pa
    assert young.jet.peak_pressure_Pa_effective == pytest.approx(7277.0, abs=1.5)
    assert young.jet.peak_pressure(10.0) == pytest.approx(young.jet.peak_pressure() / 4)
    assert young.jet.a_m == pytest.approx(1e-3)
    for l in young.layers:
        assert l.tau_d_s == pytest.approx(0.15, abs=1e-3) and l.tau_v_s == l.tau_d_s
        assert l.G1_Pa == pytest.approx(1000.0)
        assert l.K_inf_Pa == pytest.approx(l.E_inf_Pa / (3 * 0.1))
    for l in elderly.layers:
        assert l.tau_d_s == pytest.approx(16.7, abs=0.05)
    assert young.layer("SC").E_inf_Pa == 14e6
    assert young.depth_m == pytest.approx(11.11e-3) and young.size_mm[2] == pytest.approx(11.11)
    assert young.layer_tops_m == pytest.approx([0.0, 1e-5, 1.1e-4, 1.11e-3])
    assert young.probes.names == PAPER_NAMES
    assert young.probes.depth_mm == pytest.approx(PAPER_DEPTHS_MM, abs=1e-12)


def test_sigma_width_and_elastic_layer():
    s = load_scene(YOUNG, {"jet.width_convention": "sigma", "jet.width_mm": 1.0,
                           "layers.SC.E1_MPa": 0.0})
    assert s.jet.a_m == pytest.approx(math.sqrt(2) * 1e-3)
    assert s.layer("SC").tau_d_s == math.inf and s.layer("SC").tau_v_s == math.inf


@pytest.mark.parametrize("preset", sorted(LATTICE_PRESETS))
def test_z_nodes_hold_the_seven_probes(preset):
    s = load_scene(YOUNG, {"lattice.preset": preset})
    z = z_node_depths_m(s)
    assert z[0] == 0.0 and z[-1] == pytest.approx(11.11e-3, abs=1e-15)
    assert np.all(np.diff(z) > 0)
    assert len(z) == 1 + sum(LATTICE_PRESETS[preset]["cells_z"].values())
    for d in PAPER_DEPTHS_MM:
        assert np.min(np.abs(z - d * 1e-3)) < 1e-12
    # HY cells grow geometrically away from the DE-HY interface in the upper half; the
    # lower half is uniform (no jump back to small cells at mid-HY)
    hy = np.diff(z[z >= 1.11e-3 - 1e-15])
    half = len(hy) // 2
    g = s.lattice.hy_growth
    assert hy[1:half] / hy[: half - 1] == pytest.approx(g)
    assert hy[half:] == pytest.approx(np.full(half, 5e-3 / half))


def test_other_thicknesses_move_the_default_probes():
    s = load_scene(YOUNG, {"layers.DE.thickness_mm": 2.0, "lattice.preset": "coarse"})
    assert s.probes.depth_mm == pytest.approx([0, 0.005, 0.01, 0.11, 1.11, 2.11, 7.11])
    z = z_node_depths_m(s)
    assert all(np.min(np.abs(z - d * 1e-3)) < 1e-12 for d in s.probes.depth_mm)


# --- malformed scenes: (id, TOML after `extends = young`, offending key) -----------------------
BAD = [
    ("unknown_top", "foo = 1", "foo"),
    ("unknown_jet", "[jet]\nflux = 20.0", "jet.flux"),
    ("unknown_layer_key", "[layers.SC]\nE_MPa = 1.0", "layers.SC.E_MPa"),
    ("unknown_material_key", "[material]\nE0_MPa = 1.0", "material.E0_MPa"),
    ("string_for_number", '[jet]\nflux_nl_min = "20"', "jet.flux_nl_min"),
    ("bool_for_number", "[jet]\nwidth_mm = true", "jet.width_mm"),
    ("float_for_int", "[solver]\nmax_iterations = 10.5", "solver.max_iterations"),
    ("zero_thickness", "[layers.DE]\nthickness_mm = 0.0", "layers.DE.thickness_mm"),
    ("negative_E", "[layers.HY]\nE_inf_MPa = -1.0", "layers.HY.E_inf_MPa"),
    ("negative_viscosity", "[material]\neta_d_MPa_s = -1e-4", "material.eta_d_MPa_s"),
    ("zero_eta_v", "[material]\neta_v_MPa_s = 0.0", "material.eta_v_MPa_s"),
    ("nu_half", "[layers.VE]\nnu = 0.5", "layers.VE.nu"),
    ("tolerance_above_1", "[solver]\ntolerance = 1.5", "solver.tolerance"),
    ("dt_zero", "[schedule]\ndt_dwell_s = 0.0", "schedule.dt_dwell_s"),
    ("unknown_lattice_preset", '[lattice]\npreset = "huge"', "lattice.preset"),
    ("unknown_arch", '[solver]\narch = "tpu"', "solver.arch"),
    ("unknown_precision", '[solver]\nprecision = "f16"', "solver.precision"),
    ("unknown_preconditioner", '[solver]\npreconditioner = "ilu"', "solver.preconditioner"),
    ("unknown_ramp_shape", '[schedule]\nramp_shape = "cubic"', "schedule.ramp_shape"),
    ("unknown_width_convention", '[jet]\nwidth_convention = "fwhm"', "jet.width_convention"),
    ("unknown_profile", '[jet]\nprofile = "tophat"', "jet.profile"),
    ("unknown_format", '[outputs]\nformats = ["csv", "vtk"]', "outputs.formats"),
    ("return_growth_below_1", "[schedule]\nreturn_growth = 0.9", "schedule.return_growth"),
    ("layer_without_table", '[rev]\nlayers = ["SC", "VE", "DE", "HY", "FAT"]\n'
     "[lattice.cells_z]\nFAT = 2", "layers.FAT"),
    ("table_without_layer", "[layers.FAT]\nthickness_mm = 1.0", "layers.FAT"),
    ("probe_not_a_node", '[probes]\nnames = ["a"]\ndepth_mm = [0.3]', "probes.depth_mm"),
    ("probe_lengths", '[probes]\nnames = ["a", "b"]\ndepth_mm = [0.0]', "probes.depth_mm"),
    ("probe_duplicate", '[probes]\nnames = ["a", "a"]\ndepth_mm = [0.0, 0.01]', "probes.names"),
    ("SC_cells_odd", "[lattice.cells_z]\nSC = 3", "lattice.cells_z.SC"),
    ("SC_cells_one", "[lattice.cells_z]\nSC = 1", "lattice.cells_z.SC"),
    ("VE_cells_zero", "[lattice.cells_z]\nVE = 0", "lattice.cells_z.VE"),
    ("DE_cells_odd", "[lattice.cells_z]\nDE = 5", "lattice.cells_z.DE"),
    ("HY_cells_odd", "[lattice.cells_z]\nHY = 7", "lattice.cells_z.HY"),
    ("cells_for_no_layer", "[lattice.cells_z]\nFAT = 2", "lattice.cells_z.FAT"),
    ("dx0_too_small", "[lattice]\ndx0_mm = 1e-4", "lattice.dx0_mm"),
    ("dx0_too_large", "[lattice]\ndx0_mm = 5.0", "lattice.dx0_mm"),
    ("custom_without_nx", '[lattice]\npreset = "custom"\ndx0_mm = 0.1\n'
     "cells_z = { SC = 2, VE = 1, DE = 2, HY = 4 }", "lattice.nx"),
    ("table_missing", '[schedule]\nramp_shape = "table"', "schedule.ramp_table"),
    ("table_not_at_origin", '[schedule]\nramp_shape = "table"\n'
     "ramp_table = [[0.0, 0.1], [9.1, 1.0]]", "schedule.ramp_table"),
    ("table_not_ending_at_1", '[schedule]\nramp_shape = "table"\n'
     "ramp_table = [[0.0, 0.0], [9.1, 0.9]]", "schedule.ramp_table"),
    ("table_time_not_increasing", '[schedule]\nramp_shape = "table"\n'
     "ramp_table = [[0.0, 0.0], [5.0, 0.5], [5.0, 0.6], [9.1, 1.0]]", "schedule.ramp_table"),
    ("table_end_not_ramp", '[schedule]\nramp_shape = "table"\n'
     "ramp_table = [[0.0, 0.0], [8.0, 1.0]]", "schedule.ramp_table"),
    ("table_unused", "[schedule]\nramp_table = [[0.0, 0.0], [9.1, 1.0]]", "schedule.ramp_table"),
    ("snapshot_after_end", "[outputs]\nsnapshot_times_s = [30.0]", "outputs.snapshot_times_s"),
    ("negative_dwell", "[schedule]\ndwell_s = -1.0", "schedule.dwell_s"),
    ("zero_ramp", "[schedule]\nramp_s = 0.0", "schedule.ramp_s"),
    ("negative_return", "[schedule]\nreturn_s = -1.0", "schedule.return_s"),
    ("effect_without_kind", "[[effects]]\nE2_MPa = 1e-3", "effects[0].kind"),
    ("effect_param_string", '[[effects]]\nkind = "x"\nmode = "fast"', "effects[0].mode"),
    ("size_wrong_length", "[rev]\nsize_mm = [15.0]", "rev.size_mm"),
    ("size_z_not_the_sum", "[rev]\nsize_mm = [15.0, 15.0, 12.0]", "rev.size_mm"),
    ("missing_thickness", '[rev]\nlayers = ["SC", "VE", "DE", "HY", "FAT"]\n'
     "[lattice.cells_z]\nFAT = 2\n[layers.FAT]\nE_inf_MPa = 1.0", "layers.FAT.thickness_mm"),
    ("name_not_string", "name = 3", "name"),
    ("extends_missing_file", 'extends = "no_such_parent.toml"', "extends"),
    ("extends_cycle", 'extends = "other.toml"', "extends"),
    ("toml_syntax", "[jet\nflux_nl_min = 1", "(toml)"),
]


@pytest.mark.parametrize("body, key", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_malformed_scene(tmp_path, body, key):
    _write(tmp_path, 'extends = "scene.toml"\n', "other.toml")  # for the cycle
    text = body if body.startswith("extends") else f'extends = "{YOUNG}"\n{body}\n'
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert f": {key}" in msg and "; allowed: " in msg
    assert msg.startswith(str(tmp_path))  # names the file


def test_malformed_list_is_long_enough():
    assert len({b[0] for b in BAD}) == len(BAD) >= 22


def test_missing_top_level_file():
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene("does/not/exist.toml")


SCENE_MODULES = ("scene", "scene_schema", "lattice_presets", "scene_values", "scene_checks",
                 "scene_toml", "scene_overrides")


@pytest.mark.parametrize("name", SCENE_MODULES)
def test_scene_modules_do_not_import_taichi(name):
    import ast
    import importlib
    mod = importlib.import_module(f"taichi_skin.{name}")
    tree = ast.parse(Path(mod.__file__).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom) and n.module}
    # effects: to check effect parameters at load time (it imports taichi only to build them)
    assert "taichi" not in imported and imported <= {"copy", "json", "math", "re", "types",
                                                     "typing", "dataclasses", "pathlib",
                                                     "numpy", "tomllib", "tomli", "effects",
                                                     "warnings", *SCENE_MODULES}


def test_preset_override_after_round_trip():
    """A scene written out and overridden with another preset gets that preset's cells (the
    fit's finer-lattice check and the diagnosis's error floor rely on it); keys set apart
    from the preset stay."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    from taichi_skin.scene_overrides import apply_overrides
    young = Path(__file__).resolve().parents[1] / "scenes" / "young_in_vivo.toml"
    tiny = load_scene(young, {"lattice.preset": "tiny"})
    coarse = apply_overrides(tiny, {"lattice.preset": "coarse"})
    want = LATTICE_PRESETS["coarse"]
    assert (coarse.lattice.nx, coarse.lattice.dx0_mm, coarse.lattice.cells_z) == \
        (want["nx"], want["dx0_mm"], want["cells_z"])
    own = apply_overrides(load_scene(young, {"lattice.preset": "tiny", "lattice.nx": 5}),
                          {"lattice.preset": "coarse"})
    assert own.lattice.nx == 5 and own.lattice.ny == 5 and own.lattice.dx0_mm == want["dx0_mm"]
    again = load_scene(tomllib.loads(scene_to_toml(tiny)))
    assert again.lattice == tiny.lattice


def test_overrides_match_the_same_keys_read_from_a_file():
    """A Scene overridden in place equals the file read with the same overrides, and a bad
    value is refused with the same line as from the file."""
    from taichi_skin.scene_overrides import apply_overrides
    young = SCENES / "young_in_vivo.toml"
    base = load_scene(young)
    for ov in ({"layers.HY.E_inf_MPa": 3, "jet.flux_nl_min": 25, "schedule.dwell_s": 2.0},
               {"lattice.preset": "coarse"}, {"lattice.cells_z.HY": 16},
               {"solver.tolerance": 1e-8, "outputs.snapshot_times_s": [1.0]},
               {"effects": [{"kind": "sensor_drift", "drift_um_per_s": 1.0}]}):
        got = apply_overrides(base, ov)
        assert got == load_scene(young, ov) and got.source == base.source
        assert repr(got) == repr(load_scene(young, ov))      # ints became floats alike
    assert base == load_scene(young)                          # the base is not changed
    for ov in ({"layers.HY.E_inf_MPa": -1.0}, {"jet.foo": 1.0}, {"lattice.preset": "nope"},
               {"solver.arch": "tpu"}, {"layers.XX.nu": 0.3},
               {"outputs.snapshot_times_s": [99.0]}):
        with pytest.raises(SceneError) as from_file:
            load_scene(young, ov)
        with pytest.raises(SceneError) as in_place:
            apply_overrides(base, ov)
        assert str(in_place.value) == str(from_file.value) and "\n" not in str(in_place.value)


def test_material_override_sets_every_layer_and_none_deletes():
    from taichi_skin.scene_overrides import apply_overrides
    base = load_scene(SCENES / "young_in_vivo.toml")
    got = apply_overrides(base, {"material.E1_MPa": 0.004, "layers.HY.E1_MPa": 0.01})
    assert [l.E1_MPa for l in got.layers] == [0.004, 0.004, 0.004, 0.01]
    assert apply_overrides(got, {"layers.HY.eta_v_MPa_s": math.inf}).layers[-1].tau_v_s == math.inf
    assert apply_overrides(base, {"schedule.ramp_s": None}).schedule.ramp_s == 9.1
    with pytest.raises(SceneError, match="layers.HY.E1_MPa: missing"):
        apply_overrides(base, {"layers.HY.E1_MPa": None})
