"""Monte Carlo engine: on-the-fly metrics against a full logged trajectory, failure isolation,
reproducibility across chunk sizes / device counts / a SIGKILL + resume / two processes."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import hosmjax as hj
from hosmjax import (
    build_case,
    parse_study,
    read_results,
    report,
    run_cases,
    run_study,
    summary_table,
)
from hosmjax._cli import main
from hosmjax._montecarlo import group_config

ROOT = Path(__file__).resolve().parents[1]

# 6 cases: 3 nominal ones and 3 with 300x the initial estimate errors (these fail).
STUDY = """
[study]
name = "tiny"
cases = 3
seed = 11
scenario = "b"
log_cases = 2

[simulation]
dt = 0.01
duration = 2.0

[metrics]
settle_time = 0.5
every = 5

[plant]
m = {dist = "normal", mean = 2.0, std = 0.1}
Iz = {dist = "uniform", low = 1.1, high = 1.4}

[disturbance.sinusoid]
phase = {dist = "uniform", low = 0.0, high = 3.0}

[noise]
std = 1e-4

[initial]
estimate_scale = {grid = [1.0, 300.0]}
"""
CHUNK = 2
# tuned gains, all different from the paper's (and from the study's defaults)
TUNED = dict(gamma=(4.0, 3.0, 2.0, 1.8), alpha=(1.3, 1.2), filter_time_constant=0.03,
             position_poles=(-4.0, -4.5, -5.5, -6.0), yaw_poles=(-4.0, -6.0))  # fmt: skip


@pytest.fixture(scope="module")
def study():
    return parse_study(STUDY)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, study):
    out = tmp_path_factory.mktemp("mc") / "ref"
    ds = run_study(study, out, chunk_size=CHUNK)
    return out, ds


@pytest.fixture(scope="module")
def tuned_run(tmp_path_factory, study):
    """The study run with a gains file (`run_study(..., gains=PATH)`)."""
    d = tmp_path_factory.mktemp("mc_gains")
    path = hj.save_gains(hj.TunableGains.from_values(**TUNED), d / "tuned.json")
    ds = run_study(study, d / "run", chunk_size=CHUNK, gains=path)
    return path, d / "run", ds


def interrupt_when(cmd, env, ready, timeout=600.0):
    """Run `cmd`, send it SIGINT (Ctrl-C) once `ready()` holds, and return its exit code and
    standard error.

    A test run started where Ctrl-C is ignored (a background job of a shell without job
    control, `nohup`) ignores SIGINT itself, and a command it starts would inherit that and
    run to its end. So while the command starts, this process catches SIGINT (Python's own
    handler): the command then begins with SIGINT at its default, as from a terminal."""
    import signal
    import time

    before = signal.getsignal(signal.SIGINT)
    if before is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        p = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE)
    finally:
        signal.signal(signal.SIGINT, before)
    deadline = time.time() + timeout
    while p.poll() is None and time.time() < deadline and not ready():
        time.sleep(0.02)
    assert p.poll() is None, "the command ended before it could be interrupted"
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=120)[1].decode()
    return p.returncode, err


def _env(tmp, devices=1):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    hj.use_multi_output_fusion(env)  # as this run has it, whoever imports JAX first
    # the run's compilation cache (conftest.py) comes with os.environ
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_study_runs_and_fails_where_expected(reference, study):
    out, ds = reference
    assert ds.case.values.tolist() == list(range(6))
    assert (out / "results.nc").exists() and (out / "traces.nc").exists()
    scale = ds["initial.estimate_scale"].values
    assert np.all(ds.status.values[scale == 1.0] == hj.Status.OK)
    assert np.all(ds.status.values[scale == 300.0] != hj.Status.OK)
    assert np.all(np.isfinite(ds.fail_time.values[scale == 300.0]))
    assert ds.attrs["study_toml"] == STUDY
    assert ds.attrs["hosmjax_version"] == hj.__version__
    sampled = hj.sample_inputs(study, range(6))["plant.m"]
    np.testing.assert_array_equal(ds["plant.m"].values, sampled)


def test_refuses_to_overwrite_and_resume_of_finished_is_a_no_op(reference, study):
    out, ds = reference
    with pytest.raises(ValueError, match="finished study"):
        run_study(study, out, chunk_size=CHUNK)
    other = parse_study(STUDY.replace("seed = 11", "seed = 12"))
    with pytest.raises(ValueError, match=r"different study: study.seed \(11 -> 12\) differ"):
        run_study(other, out, chunk_size=CHUNK, resume=True)
    # a comment or another layout is the same study
    same = parse_study("# the same study, commented\n" + STUDY.replace(" = ", "="))
    again = run_study(same, out, chunk_size=CHUNK, resume=True)
    xr.testing.assert_identical(again, ds)


def test_failing_case_does_not_change_other_cases(reference, study):
    _, ds = reference
    # case 0 next to a failing case (3), and alone (padded with itself)
    _, with_failure, _ = run_cases(study, [0, 3], CHUNK)
    _, alone, _ = run_cases(study, [0], CHUNK)
    assert with_failure["status"][1] != hj.Status.OK
    for name in ("tracking_rms", "estimation_rms", "rotor_force_tv", "settling_time"):
        ref = ds[name].sel(case=0).values
        np.testing.assert_array_equal(with_failure[name][0], ref)
        np.testing.assert_array_equal(alone[name][0], ref)


def test_metrics_match_a_full_logged_trajectory(reference, study):
    """Independent computation: `simulate` with log_every=1, metrics by numpy."""
    _, ds = reference
    _check_against_trajectory(ds, study, [0, 4])  # an ok case and a failing one


def _check_against_trajectory(ds, study, idx, gains=None):
    """The metrics of the cases `idx` of `ds` against a direct `simulate_batch` of the same
    cases (logged at every step, metrics by numpy); with `gains` (`TunableGains`) the
    study's loops get them by `TunableGains.apply`."""
    statics = study.groups()[0]
    inputs = hj.sample_inputs(study, idx)
    pairs = [
        build_case(study.terms, statics, {k: jnp.asarray(v[i]) for k, v in inputs.items()})
        for i in range(len(idx))
    ]
    loops = [p[0] if gains is None else gains.apply(p[0]) for p in pairs]
    loops = hj.stack_cases(loops)
    cases = hj.stack_cases([p[1] for p in pairs])
    solver = group_config(statics).solver  # the study's plant solver
    cfg = hj.SimulationConfig(dt=0.01, duration=2.0, log_every=1, solver=solver)
    res = hj.simulate_batch(loops, cases, cfg, batch_loop=True)
    tr = eqx.filter(res.trajectory, eqx.is_array)
    for j, i in enumerate(idx):
        t = np.asarray(tr.t[j])
        status_after = np.asarray(tr.status[j])
        alive = np.concatenate([[True], status_after[:-1] == 0])
        e = np.asarray(tr.tracking_error[j])
        win = alive & (t >= 0.5)
        m = ds.sel(case=i)
        assert int(m.status) == int(res.status[j])
        np.testing.assert_allclose(float(m.fail_time), float(res.fail_time[j]))
        if win.any():
            rms = np.sqrt(np.mean(e[win] ** 2, axis=0))
            np.testing.assert_allclose(m.tracking_rms.values, rms, rtol=1e-10)
            peak = np.abs(e[win]).max(0)
            np.testing.assert_allclose(m.tracking_peak.values, peak, rtol=1e-10)
        else:
            assert np.all(np.isnan(m.tracking_rms.values))
        x = np.asarray(tr.state[j])
        tilt = np.maximum(np.abs(x[:, 4]), np.abs(x[:, 5]))[alive].max()
        np.testing.assert_allclose(float(m.peak_tilt), tilt, rtol=1e-10)
        f = np.asarray(tr.rotor_forces[j])[alive]
        np.testing.assert_allclose(
            m.rotor_force_tv.values, np.abs(np.diff(f, axis=0)).sum(0), rtol=1e-9
        )
        np.testing.assert_allclose(m.rotor_force_max.values, f.max(0), rtol=1e-10)
        dec = win & np.isin(np.arange(t.size), hj.decimated_steps(t.size // 5, 5))
        if not dec.any():
            assert np.all(np.isnan(m.disturbance_rms.values))
            continue
        est = np.asarray(tr.estimates[j])[dec][:, :, :4]  # (k, output, order)
        true = np.swapaxes(np.asarray(tr.true_derivatives[j])[dec][:, :4], 1, 2)
        est_rms = np.sqrt(np.mean((est - true) ** 2, axis=0))
        est_rms[3, 2:] = np.nan
        np.testing.assert_allclose(m.estimation_rms.values, est_rms, rtol=1e-9)
        d = np.asarray(tr.disturbance_estimate[j] - tr.lumped_disturbance[j])[dec]
        np.testing.assert_allclose(m.disturbance_rms.values, np.sqrt(np.mean(d**2, 0)), rtol=1e-9)
        if int(m.status) == 0:
            over = np.where(alive & (np.abs(e[:, :3]).max(1) > 0.05))[0]
            expect = t[over[-1]] + 0.01 if over.size else 0.0
            if over.size and over[-1] == t.size - 1:  # outside the band at the end
                expect = np.inf
            np.testing.assert_allclose(float(m.settling_time), expect, rtol=1e-12)


def test_study_with_gains_file_runs_with_those_gains(tuned_run, reference, study):
    path, out, ds = tuned_run
    _, ref = reference
    gains = hj.load_gains(path)
    # the record: the file's gains in the attributes, in OUT/gains.json (a gains file)
    # (equal to the last bits: the record is re-exported through the gains' log coordinates)
    assert hj.same_gains(json.loads(ds.attrs["gains"]), gains.to_dict())
    assert ds.attrs["gains_source"] == str(path)
    assert hj.same_gains(hj.load_gains(out / "gains.json").to_dict(), gains.to_dict())
    assert hj.same_gains(json.loads(hj.read_traces(out).attrs["gains"]), gains.to_dict())
    assert "gains: tuned, from " + str(path) in summary_table(ds)
    # the study quantities the gains replace are not reported as inputs
    for name in ("controller.position_pole", "controller.yaw_pole", "loop.filter_time_constant"):
        assert name in ref and name not in ds
    # same cases (inputs, failures), other numbers than with the study's own gains
    np.testing.assert_array_equal(ds["plant.m"].values, ref["plant.m"].values)
    ok = ref.status.values == hj.Status.OK
    assert np.array_equal(ds.status.values == hj.Status.OK, ok)
    rel = np.abs(ds.tracking_rms.values[ok] / ref.tracking_rms.values[ok] - 1.0)
    assert rel.min() > 1e-3, rel
    # and the numbers of a direct simulation with `TunableGains.apply`
    _check_against_trajectory(ds, study, [0, 4], gains=gains)


def test_resume_refuses_other_gains(tuned_run, reference, study, tmp_path, capsys):
    path, out, ds = tuned_run
    other = hj.save_gains(hj.TunableGains.paper(), tmp_path / "paper.json")
    # a finished study: resumed as is with its gains, refused with others or none
    xr.testing.assert_identical(run_study(study, out, resume=True, gains=path), ds)
    with pytest.raises(ValueError, match="different gains.*tuned.json.*not the gains of"):
        run_study(study, out, chunk_size=CHUNK, resume=True, gains=other)
    with pytest.raises(ValueError, match="different gains.*not the study's own gains"):
        run_study(study, out, chunk_size=CHUNK, resume=True)
    with pytest.raises(ValueError, match="different gains: it was started with the study's own"):
        run_study(study, reference[0], chunk_size=CHUNK, resume=True, gains=path)
    # a partial one: the last chunk is missing
    part = tmp_path / "part"
    shutil.copytree(out, part)
    for name in ("results.nc", "traces.nc", "chunks/cases_00000004_00000006.nc"):
        (part / name).unlink()
    (tmp_path / "study.toml").write_text(STUDY)
    args = ["montecarlo", str(tmp_path / "study.toml"), "--out", str(part), "--resume",
            "--chunk-size", str(CHUNK), "--no-progress", "--no-plots"]  # fmt: skip
    assert main([*args, "--gains", str(other)]) == 2
    err = capsys.readouterr().err
    assert "different gains" in err and str(path) in err and str(other) in err
    with pytest.raises(ValueError, match="different gains"):
        run_study(study, part, chunk_size=CHUNK, resume=True)
    assert not (part / "chunks" / "cases_00000004_00000006.nc").exists()
    # the same gains (here the study's own record of them) finish it: the same results
    resumed = run_study(study, part, chunk_size=CHUNK, resume=True, gains=part / "gains.json")
    xr.testing.assert_identical(resumed, ds)
    # gains fix the controller's poles and the filter constant: a study must not vary them
    sweep = parse_study(STUDY + "\n[controller]\nposition_pole = {grid = [4.0, 5.0]}\n")
    with pytest.raises(ValueError, match="varies controller.position_pole"):
        run_study(sweep, tmp_path / "sweep", gains=path)
    assert not (tmp_path / "sweep").exists()


KILLER = """
import os, signal, sys
import hosmjax._montecarlo as mc
from hosmjax._cli import main
_write = mc.write_dataset
calls = []
def write(ds, path):
    if "cases_" in str(path):
        calls.append(path)
        if len(calls) == 2:  # killed while writing the second chunk
            ds.to_netcdf(str(path) + ".partial", engine="h5netcdf")
            os.kill(os.getpid(), signal.SIGKILL)
    return _write(ds, path)
mc.write_dataset = write
sys.exit(main())  # a command-line process (its arguments from sys.argv)
"""


def test_two_devices_other_chunk_size_killed_and_resumed(reference, tmp_path):
    """A study killed while writing its second chunk resumes to the uninterrupted study, and
    the resumed process loads the chunk program the killed one compiled (the command's own
    compilation cache, OUT/jax_cache, instead of the test run's)."""
    _, ref = reference
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "run"
    args = ["montecarlo", str(tmp_path / "study.toml"), "--out", str(out), "--chunk-size", "4",
            "--no-progress", "--no-plots"]  # fmt: skip
    env = _env(tmp_path, devices=2)
    del env["JAX_COMPILATION_CACHE_DIR"]
    env["JAX_LOG_COMPILES"] = "1"
    p = subprocess.run([sys.executable, "-c", KILLER, *args], env=env, capture_output=True)
    assert p.returncode == -9, p.stderr.decode()[-2000:]
    times = _xla_compile_times(p.stderr.decode())
    longest = max(times, key=times.get)  # the chunk program
    assert not (out / "results.nc").exists()
    assert sorted(f.name for f in (out / "chunks").glob("cases_*.nc")) == [
        "cases_00000000_00000004.nc"
    ]
    cached = sorted(f.name for f in (out / hj.COMPILE_CACHE).iterdir())
    assert cached  # the chunk program, written when it was compiled
    # without --resume it refuses to touch the partial study
    p = subprocess.run([sys.executable, "-m", "hosmjax", *args], env=env, capture_output=True)
    assert p.returncode == 2 and b"--resume" in p.stderr
    p = subprocess.run([sys.executable, "-m", "hosmjax", *args, "--resume"], env=env,
                       capture_output=True)  # fmt: skip
    err = p.stderr.decode()
    assert p.returncode == 0, err[-2000:]
    # loaded from the cache, not compiled again (and nothing new written to it)
    hit = "jit_" + longest.removeprefix("jit(").removesuffix(")")
    assert f"Persistent compilation cache hit for '{hit}'" in err, err[-2000:]
    assert sorted(f.name for f in (out / hj.COMPILE_CACHE).iterdir()) == cached
    _assert_same_study(read_results(out), ref)
    assert not list((out / "chunks").glob("*.partial"))  # the killed writer's, removed


def test_without_multi_output_fusion_the_same_study_to_rounding(reference, tmp_path):
    """A command-line run with --no-fusion (XLA's multi-output fusion off, as a library call
    without the flag has it; the test run has it on) gives the reference study to rounding
    on this short horizon (the chattering of a long one amplifies rounding as it amplifies a
    1e-15 change of the initial state), and each dataset records its setting. A study
    resumed with the other setting merges with the attribute "mixed" and a warning."""
    _, ref = reference
    assert ref.attrs["xla_multi_output_fusion"] == 1
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "plain"
    cmd = [sys.executable, "-m", "hosmjax", "montecarlo", str(tmp_path / "study.toml"),
           "--out", str(out), "--chunk-size", str(CHUNK), "--no-progress", "--no-plots",
           "--no-fusion"]  # fmt: skip
    env = dict(_env(tmp_path), XLA_FLAGS="--xla_force_host_platform_device_count=1")
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    ds = read_results(out)
    assert ds.attrs["xla_multi_output_fusion"] == 0
    _assert_same_study(ds, ref, rtol=1e-10, other_attrs=("xla_multi_output_fusion",))
    # the last chunk again, in this process (fusion on)
    (out / "results.nc").unlink()
    (out / "traces.nc").unlink()
    last = sorted((out / "chunks").glob("cases_*.nc"))[-1]
    last.unlink()
    with pytest.warns(UserWarning, match="differ in XLA's multi-output fusion"):
        mixed = run_study(parse_study(STUDY), out, chunk_size=CHUNK, resume=True)
    assert mixed.attrs["xla_multi_output_fusion"] == "mixed"
    xr.testing.assert_allclose(mixed.drop_attrs(), ref.drop_attrs(), rtol=1e-10)


def _xla_compile_times(log: str) -> dict[str, float]:
    """The longest XLA compilation of each program in a JAX compilation log [s]."""
    times: dict[str, float] = {}
    for name, t in re.findall(r"Finished XLA compilation of (\S+) in ([0-9.]+) sec", log):
        times[name] = max(times.get(name, 0.0), float(t))
    return times


def _assert_same_study(ds, ref, rtol=1e-12, other_attrs=()):
    """Inputs, status codes and failure times bit for bit; the metrics to `rtol` (1e-12: a
    program sharded over two devices is compiled differently and may differ in the last
    bits); the attributes equal but for `other_attrs`."""
    same = lambda attrs: {k: v for k, v in attrs.items() if k not in other_attrs}  # noqa: E731
    assert same(ds.attrs) == same(ref.attrs)
    for name in ref.data_vars:
        if ref[name].attrs.get("role") == "metric" and ref[name].dtype.kind == "f":
            if name != "fail_time":
                xr.testing.assert_allclose(ds[name], ref[name], rtol=rtol, atol=0)
                continue
        xr.testing.assert_identical(ds[name], ref[name])


def test_report_table_and_plots(reference, capsys):
    out, _ = reference
    assert main(["report", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "failure rate 3/6" in text and "Wilson" in text
    table, paths = report(out, failure_map=("initial.estimate_scale", "plant.m"))
    assert any(p.endswith("failure_map_initial-estimate-scale_plant-m.png") for p in paths)
    assert "settling_time [s]" in table
    # a component of a vector input; a map over other inputs does not replace the first
    _, more = report(out, failure_map=("disturbance.sinusoid.phase[2]", "plant.m"))
    assert any(p.endswith("failure_map_disturbance-sinusoid-phase-2_plant-m.png") for p in more)
    assert all(Path(p).exists() for p in paths + more)
    with pytest.raises(ValueError, match=r"components \[0\] to \[5\]"):
        report(out, failure_map=("disturbance.sinusoid.phase[6]", "plant.m"))
    with pytest.raises(ValueError, match="its inputs: .*plant.m"):
        report(out, failure_map=("plant.mass", "plant.m"), plots=False)
    assert any(p.endswith("error_bands.png") for p in paths)
    assert all(Path(p).exists() for p in paths)


@pytest.mark.slow  # a command and its two Dask workers, each compiling the chunk program
def test_command_line_on_a_local_dask_cluster(reference, tmp_path):
    """`hosmjax montecarlo --cluster local:2`: the chunks run as tasks of two Dask worker
    processes and the merged dataset is the single-process one."""
    pytest.importorskip("distributed")
    _, ref = reference
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "dask"
    cmd = [sys.executable, "-m", "hosmjax", "montecarlo", str(tmp_path / "study.toml"),
           "--out", str(out), "--chunk-size", str(CHUNK), "--cluster", "local:2",
           "--no-progress", "--no-plots"]  # fmt: skip
    p = subprocess.run(cmd, env=_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    xr.testing.assert_identical(read_results(out).drop_attrs(), ref.drop_attrs())
    assert (out / "jax_cache").is_dir()  # the workers' persistent compilation cache


def test_study_size_counts_what_the_run_produces(reference, study):
    """The size estimate from counts alone: its chunks are the plan's, its case-steps the
    cases' control periods, and its bytes those of the merged dataset's values (to the few
    labels it does not count)."""
    out, ds = reference
    size = hj.study_size(study, CHUNK)
    from hosmjax._montecarlo import plan_chunks

    assert size["cases"] == ds.sizes["case"] == study.n_cases
    assert size["chunks"] == len(plan_chunks(study, CHUNK))
    assert size["case_steps"] == sum(
        study.cases_per_group * group_config(g).n_steps for g in study.groups()
    )
    values = sum(v.size for v in ds.data_vars.values())
    assert size["results_bytes"] == pytest.approx(8 * values, rel=0.05)
    traces = hj.read_traces(out) if study.log_cases else None
    if traces is not None:
        assert size["traces_bytes"] == traces["tracking_error"].size * 8


def test_a_study_over_its_time_limit_stops_after_the_calibration(reference, study, tmp_path):
    """With a time limit the study is timed on its second chunk; over the limit it stops with
    how long it would take, keeping both chunks, and a resumed run gives the same study."""
    _, ref = reference
    out = tmp_path / "long"
    with pytest.raises(ValueError, match=r"would take about .*--resume --yes"):
        run_study(study, out, chunk_size=CHUNK, time_limit_s=1e-9)
    assert len(list((out / "chunks").glob("cases_*.nc"))) == 2
    assert not (out / "results.nc").exists()
    xr.testing.assert_identical(run_study(study, out, chunk_size=CHUNK, resume=True), ref)


def test_report_of_a_read_only_study_still_gives_its_table(reference, monkeypatch):
    """A study directory that cannot be written (another user's, a read-only mount): the
    table, and a note instead of the plots."""
    import hosmjax._montecarlo as mc

    out, _ = reference
    monkeypatch.setattr(mc.os, "access", lambda path, mode: False)
    table, paths = report(out)
    assert "failure rate 3/6" in table and "not writable" in table and "--no-plots" in table
    assert paths == []


@pytest.mark.slow  # two processes, each compiling the chunk program
def test_montecarlo_interrupted_by_sigint_resumes_to_the_same_study(reference, tmp_path):
    """Ctrl-C (SIGINT) to a running `hosmjax montecarlo` once its first chunk is on disk:
    exit 130 with the way to go on and no traceback, the finished chunks kept, and
    `--resume` ends with the study of an uninterrupted run."""
    _, ref = reference
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "run"
    args = ["montecarlo", str(tmp_path / "study.toml"), "--out", str(out), "--chunk-size", "1",
            "--no-progress", "--no-plots"]  # fmt: skip
    env = _env(tmp_path)
    code, err = interrupt_when([sys.executable, "-m", "hosmjax", *args], env,
                               lambda: any((out / "chunks").glob("cases_*.nc")))  # fmt: skip
    assert code == 130, err[-2000:]
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    kept = sorted(f.name for f in (out / "chunks").glob("cases_*.nc"))
    assert kept and not (out / "results.nc").exists()
    r = subprocess.run([sys.executable, "-m", "hosmjax", *args, "--resume"], env=env,
                       capture_output=True)  # fmt: skip
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    _assert_same_study(read_results(out), ref)


def test_merged_static_strings_keep_their_full_width(tmp_path, monkeypatch):
    """A static string input gridded over compiled groups ("observer", then the longer
    "finite_difference"): the merged results hold each value whole (the first chunk file's
    encoding must not fix the width of the others). What is under test is the chunk files and
    their merge, so each group's simulation is replaced by metrics of the right shapes (the
    two groups' loops would be two programs to compile)."""
    import hosmjax._montecarlo as mc

    def no_simulation(study, indices, chunk_size=None, n_devices=1, **kwargs):
        idx = np.asarray(indices)
        metrics = {name: np.full((idx.size, *(len(mc.COORDS[d]) for d in dims)), 0.5)
                   for name, dims in mc.METRIC_DIMS.items()}  # fmt: skip
        return hj.sample_inputs(study, idx), metrics, np.zeros((idx.size, 0))

    monkeypatch.setattr(mc, "run_cases", no_simulation)
    text = STUDY.replace("log_cases = 2", "log_cases = 0") + (
        '\n[loop]\nderivative_source = {grid = ["observer", "finite_difference"]}\n'
        "compensate_disturbance = false\n"
    )
    study = parse_study(text)
    ds = run_study(study, tmp_path / "s", chunk_size=CHUNK)
    assert len(study.groups()) == 2 and len(list((tmp_path / "s" / "chunks").iterdir())) == 6
    values = ds["loop.derivative_source"].values
    assert sorted(set(values.tolist())) == ["finite_difference", "observer"]
    assert read_results(tmp_path / "s")["loop.derivative_source"].values.tolist() == list(values)
