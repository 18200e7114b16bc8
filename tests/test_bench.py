"""The benchmark suite behind `hosmjax bench` (a smoke run; slow: it compiles the full loop)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a benchmark process compiling the full loop and its bounds
def test_bench_quick_writes_the_table(tmp_path):
    out = tmp_path / "suite.json"
    cmd = [sys.executable, "-m", "hosmjax", "bench", "--quick", "--out", str(out),
           "--sections", "loop", "lie", "numpy", "montecarlo"]  # fmt: skip
    # without the test run's fusion flag: the suite turns the fusion on itself
    env = dict(os.environ, XLA_FLAGS="")
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert {r["n_cases"] for r in data["loop"]} == {1, 64}
    assert all(r["case_steps_per_s"] > 0 and r["compile_s"] > 0 for r in data["loop"])
    # the host is split into one device per core, and N = 64 uses them all
    assert max(r["n_devices"] for r in data["loop"]) == len(data["meta"]["devices"])
    assert data["meta"]["xla_multi_output_fusion"] is True  # as the command line has it
    assert data["lie"]["max_relative_difference"] < 1e-12
    assert data["speedup_vs_numpy"]["ratio"] > 0
    assert {(r["bound"], r["n_cases"]) for r in data["bounds"]} == {
        (b, n) for b in ("diffrax RK4, trivial field", "plant step alone") for n in (1, 64)
    }
    assert all(r["case_steps_per_s"] > 0 for r in data["bounds"])
    assert {r["solver"] for r in data["montecarlo"]} == {"rk4", "unrolled_rk4"}
    # the steady throughput is a difference of two horizons' times: positive where it is
    # resolved (larger than their spread), NaN where it is not, never a negative rate
    for r in data["montecarlo"]:
        assert r["end_to_end_case_steps_per_s"] > 0, r
        rate = r["steady_case_steps_per_s"]
        assert rate > 0 if r["steady_resolved"] else math.isnan(rate), r
    assert data["roofline"]["flops_per_case_step"] > 1000  # the loop step's work, not a stub
    assert data["roofline"]["kernels_per_step"] > 10
    assert {r["n_cases"] for r in data["loop_vs_bound"]} == {1, 64}


def _suite():
    sys.path.insert(0, str(ROOT / "experiments" / "benchmarks"))
    import suite

    return suite


def test_bound_programs_integrate_what_they_claim():
    """The benchmark's bounds do the work they are named for: diffrax's RK4 on x' = -x/1000
    over the horizon (against the exact exponential), and the plant stepped with the input
    held at zero (against an adaptive diffrax solve of the same model and disturbance)."""
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import hosmjax as hj

    suite = _suite()
    config = suite._loop_config(0.05)
    programs = suite.bound_programs(config)
    assert set(programs) == {"diffrax RK4, trivial field", "plant step alone"}
    cases = suite.batch_cases(2)
    # off hover (hover is an equilibrium) and a disturbance acting from t = 0 (the paper's
    # starts at 10 s), so that every term of the right-hand side is in the check
    offset = jnp.array([0, 0, 0, 0, 0.2, -0.1, 0.5, -0.3, 0.2, 0.3, -0.2, 0.1, 1.0, 0.5])
    disturbance = hj.SwitchedSinusoid(
        amplitude=(2.0, -1.0, 1.5, 0.09, 0.01, 0.2), frequency=30.0, phase=0.3, switch_time=0.0
    )
    cases = eqx.tree_at(
        lambda c: (c.x0, c.disturbance), cases,
        (cases.x0 + offset, hj.stack_cases([hj.Case(disturbance=disturbance)] * 2).disturbance),
    )  # fmt: skip
    x0 = np.asarray(cases.x0)
    trivial = np.asarray(jax.jit(jax.vmap(programs["diffrax RK4, trivial field"]))(cases))
    # RK4's error is 1e-21 here: what remains is the rounding of 50 steps (a few 1e-16)
    np.testing.assert_allclose(trivial, x0 * np.exp(-1e-3 * 0.05), rtol=2e-14, atol=0)

    plant = np.asarray(jax.jit(jax.vmap(programs["plant step alone"]))(cases))
    case = jax.tree_util.tree_map(lambda a: a[1], cases)
    args = hj.PlantArgs(disturbance=case.disturbance, wind=jnp.zeros(3))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, x, a: case.plant.vector_field(t, x, jnp.zeros(4), a)),
        diffrax.Dopri8(), t0=0.0, t1=0.05, dt0=1e-3, y0=case.x0, args=args,
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-15),
    )  # fmt: skip
    # RK4's error at dt = 1e-3 over 50 steps is 1e-11 here; leaving the disturbance out
    # would change the velocities by about 0.05 and a step less moves the positions by about 5e-4
    np.testing.assert_allclose(plant[1], np.asarray(sol.ys[-1]), rtol=0, atol=1e-10)
    assert np.max(np.abs(plant[1] - x0[1])) > 1e-2  # the plant moved
