"""Study configuration: validation before any simulation, grids, reproducible sampling."""

from pathlib import Path

import numpy as np
import pytest

import hosmjax as hj
from hosmjax import load_study, parse_study, sample_inputs
from hosmjax._montecarlo import plan_chunks
from hosmjax._study import Dist, Fixed, Grid

SWEEPS = sorted((Path(__file__).resolve().parents[1] / "sweeps").glob("*.toml"))

BASE = """
[study]
cases = 5
seed = 3
scenario = "b"
"""


@pytest.mark.parametrize(
    "extra, key",
    [
        ("[plant]\nmass = 2.0\n", "plant.mass"),
        ("[plants]\nm = 2.0\n", "plants"),
        ("[study2]\n", "study2"),
        ("[plant]\nm = -1.0\n", "plant.m"),
        ("[plant]\nm = 'heavy'\n", "plant.m"),
        ("[plant]\nm = {dist = 'normal', mean = 2.0, std = 0.5}\n", "plant.m"),
        ("[plant]\nm = {dist = 'gamma', k = 2.0}\n", "plant.m.dist"),
        ("[plant]\nm = {dist = 'uniform', low = 2.0}\n", "plant.m"),
        ("[plant]\nm = {dist = 'uniform', low = 2.0, high = 3.0, mean = 1}\n", "plant.m"),
        ("[plant]\nm = {grid = []}\n", "plant.m.grid"),
        ("[plant]\nm = {grid = [1.0, -2.0]}\n", "plant.m.grid[1]"),
        ("[simulation]\ndt = {dist = 'uniform', low = 1e-3, high = 2e-3}\n", "simulation.dt"),
        ("[simulation]\ndt = 0.0\n", "simulation.dt"),
        ("[simulation]\nsubsteps = 1.5\n", "simulation.substeps"),
        ("[simulation]\nduration = 1.234\n", "simulation.duration"),
        ("[loop]\ndiscretization = 'rk4'\n", "loop.discretization"),
        ("[loop]\ncompensate_disturbance = 1\n", "loop.compensate_disturbance"),
        ("[noise]\nstd = [1e-3, 1e-3]\n", "noise.std"),
        ("[noise]\nstd = -1e-3\n", "noise.std"),
        ("[disturbance.wind]\nvalue = 1.0\n", "disturbance.wind"),
        ("[disturbance.turbulence]\nintensity = 'light'\n", "disturbance.turbulence"),
        ("[disturbance.drag]\n[disturbance.turbulence]\nintensity = 'stormy'\n",
         "disturbance.turbulence.intensity"),
        ("[disturbance.drag]\n[disturbance.turbulence]\naltitude = 500.0\n",
         "disturbance.turbulence.altitude"),
        ("[metrics]\nsettle_time = 100.0\n", "metrics.settle_time"),
        ("[loop]\ntilt_limit = 2.0\n", "loop.tilt_limit"),
        ("[simulation]\nsolver = 'euler'\n", "simulation.solver"),
        ("[controller]\nposition_pole = {grid = [5.0, 0.0]}\n", "controller.position_pole"),
    ],
)  # fmt: skip
def test_bad_configurations_name_the_key(extra, key):
    with pytest.raises(ValueError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_study(BASE + extra)


@pytest.mark.parametrize(
    "study_table, key",
    [
        ("cases = 0", "study.cases"),
        ("cases = 'many'", "study.cases"),
        ("seed = -1", "study.seed"),
        ("scenario = 'd'", "study.scenario"),
        ("colour = 'red'", "study.colour"),
    ],
)
def test_bad_study_table(study_table, key):
    with pytest.raises(ValueError, match=key):
        parse_study(f"[study]\n{study_table}\n")


def test_invalid_toml_is_a_value_error():
    with pytest.raises(ValueError, match="invalid TOML"):
        parse_study("[study\ncases = 1")


def test_specs_defaults_and_grid_order():
    st = parse_study(
        BASE
        + """
[simulation]
dt = {grid = [0.01, 0.02]}
duration = 2.0
[metrics]
settle_time = 1.0
[plant]
m = {dist = "normal", mean = 2.0, std = 0.1}
[controller]
position_pole = {grid = [4.0, 5.0, 6.0]}
[disturbance.drag]
mean_wind = [1.0, 0.0, 0.0]
[disturbance.turbulence]
intensity = {grid = ["light", "severe"]}
"""
    )
    assert isinstance(st.specs["plant.m"], Dist)
    assert isinstance(st.specs["simulation.dt"], Grid)
    assert isinstance(st.specs["nominal.m"], Fixed)
    # scenario (b): the paper's force sinusoids are the defaults
    amp = st.specs["disturbance.sinusoid.amplitude"].value
    np.testing.assert_array_equal(amp, [2.0, 2.0, 2.0, 0.0, 0.0, 0.0])
    assert st.terms == ("sinusoid", "drag", "turbulence")
    assert st.n_static_points == 2 and st.n_dynamic_points == 6
    assert st.n_cases == 2 * 6 * 5
    assert [g["simulation.dt"] for g in st.groups()] == [0.01, 0.02]
    # turbulence intensities became W20 in m/s
    w20 = [float(v) for v in st.specs["disturbance.turbulence.intensity"].values]
    np.testing.assert_allclose(w20, [15 * 0.5144444444444445, 45 * 0.5144444444444445])
    # chunks never straddle a compiled group
    plan = plan_chunks(st, 7)
    per = st.cases_per_group
    assert all((a // per) == ((b - 1) // per) for a, b in plan)
    assert sum(b - a for a, b in plan) == st.n_cases


def test_sampling_is_per_case_and_order_free():
    st = parse_study(
        BASE
        + """
[plant]
m = {dist = "normal", mean = 2.0, std = 0.1}
Ix = {dist = "lognormal", median = 1.2, sigma = 0.05}
[disturbance.sinusoid]
phase = {dist = "uniform", low = 0.0, high = 6.283}
[initial]
estimate_scale = {grid = [1.0, 2.0]}
"""
    )
    all_ = sample_inputs(st, np.arange(st.n_cases))
    part = sample_inputs(st, [7, 2, 9])
    for k in ("plant.m", "plant.Ix", "disturbance.sinusoid.phase", "sim_key", "grid_point"):
        np.testing.assert_array_equal(part[k], all_[k][[7, 2, 9]])
    assert np.all(all_["disturbance.sinusoid.phase"] >= 0)
    assert np.all(all_["disturbance.sinusoid.phase"] <= 6.283)
    assert len(np.unique(all_["disturbance.sinusoid.phase"])) == 6 * st.n_cases
    np.testing.assert_array_equal(all_["initial.estimate_scale"], [1.0] * 5 + [2.0] * 5)
    other = sample_inputs(parse_study(BASE.replace("seed = 3", "seed = 4")), [0])
    assert other["sim_key"].tolist() != all_["sim_key"][:1].tolist()


@pytest.mark.parametrize("path", SWEEPS, ids=[p.name for p in SWEEPS])
def test_ready_made_sweeps_are_valid(path):
    text = path.read_text()
    if "[tuning]" in text:  # a tuning file: a study plus its [tuning] table
        from hosmjax._tuning import parse_tuning

        studies = [parse_tuning(text)[1]]
    elif "[compare]" in text:  # a comparison: one study per design
        studies = list(hj.parse_compare(text, where=str(path)).values())
    else:
        studies = [load_study(path)]
    assert all(st.n_cases >= 1 for st in studies)


def test_noise_stream_only_when_a_case_is_noisy():
    assert "noise" not in parse_study(BASE).terms
    noisy = parse_study(BASE + '\n[noise]\nstd = {dist = "uniform", low = 0.0, high = 1e-3}\n')
    assert noisy.terms[-1] == "noise"
    fixed = parse_study(BASE + "\n[noise]\nstd = [1e-4, 1e-4, 1e-4, 0.0]\n")
    assert "noise" in fixed.terms


@pytest.mark.parametrize("text", ["", "# only a comment\n", "[simulation]\ndt = 1e-3\n"])
def test_a_study_without_its_study_table_is_refused(text):
    with pytest.raises(ValueError, match=r"no \[study\] table"):
        parse_study(text)


def test_load_study_names_the_file(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[study]\nname = \"caf\u00e9\"\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1.toml is not UTF-8"):
        load_study(bad)
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ValueError, match=r"empty.toml: the study file has no \[study\]"):
        load_study(empty)


# The quantities in their order up to the last release of the list: a quantity's position is
# the index of its random stream (`fold_in`), so this order is part of every study's cases.
PINNED_ORDER = (
    "simulation.dt",
    "simulation.duration",
    "simulation.substeps",
    "loop.discretization",
    "loop.derivative_source",
    "loop.inner_state",
    "loop.compensate_disturbance",
    "loop.filter_time_constant",
    "loop.lipschitz",
    "loop.tilt_limit",
    "loop.divergence_bound",
    "controller.position_pole",
    "controller.yaw_pole",
    "plant.m",
    "plant.Ix",
    "plant.Iy",
    "plant.Iz",
    "plant.d",
    "plant.C",
    "nominal.m",
    "nominal.Ix",
    "nominal.Iy",
    "nominal.Iz",
    "nominal.d",
    "nominal.C",
    "disturbance.sinusoid.amplitude",
    "disturbance.sinusoid.frequency",
    "disturbance.sinusoid.phase",
    "disturbance.sinusoid.switch_time",
    "disturbance.sinusoid.reading",
    "disturbance.constant.value",
    "disturbance.step.value",
    "disturbance.step.time",
    "disturbance.drag.rho",
    "disturbance.drag.coefficients",
    "disturbance.drag.mean_wind",
    "disturbance.turbulence.intensity",
    "disturbance.turbulence.airspeed",
    "disturbance.turbulence.altitude",
    "noise.std",
    "initial.x0",
    "initial.y0",
    "initial.z0",
    "initial.psi",
    "initial.observer_offset",
    "initial.yaw_offset",
    "initial.estimate_scale",
    "metrics.settle_time",
    "metrics.settling_band",
    "metrics.every",
    "loop.high_gain_epsilon",
    "loop.eso_bandwidth",
)


def test_quantity_order_is_append_only():
    """New quantities are appended: inserting one would move every later quantity to another
    random stream and resample every study with the same seed."""
    assert tuple(q.name for q in hj.QUANTITIES[: len(PINNED_ORDER)]) == PINNED_ORDER


@pytest.mark.parametrize("fusion", [True, False])
def test_plant_solver_auto_follows_the_fusion_setting_where_gradients_are_taken(
    monkeypatch, fusion
):
    """`simulation.solver = "auto"` steps a Monte Carlo study with `UnrolledRK4`, and a
    tuning study's gradients with it too where this process has XLA's multi-output fusion on
    (read from ``XLA_FLAGS``), else with diffrax's stage loop; a named solver is taken as it
    is."""
    from hosmjax._montecarlo import group_config

    flags = f"--xla_backend_extra_options={hj.MULTI_OUTPUT_FUSION}" if fusion else ""
    monkeypatch.setenv("XLA_FLAGS", flags)
    statics = parse_study(BASE).groups()[0]
    assert statics["simulation.solver"] == "auto"
    assert isinstance(group_config(statics).solver, hj.UnrolledRK4)
    gradients = group_config(statics, gradients=True).solver
    if fusion:
        assert isinstance(gradients, hj.UnrolledRK4)
    else:
        assert gradients == hj.RK4(scan_kind="bounded")
    named = parse_study(BASE + "[simulation]\nsolver = 'rk4'\n").groups()[0]
    assert group_config(named, gradients=True).solver == hj.RK4(scan_kind="bounded")
