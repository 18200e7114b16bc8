"""Gain tuning: the objective and its aggregates, the surrogate against the exact loop, the AD
gradient against central differences, the alpha-order blend, the three optimisers (the exact
training objective never rises across accepted gradient steps), and the tuning file."""

import json

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from small_studies import compilations

import hosmjax as hj
from hosmjax import parse_tuning

STUDY = open("sweeps/tuning.toml").read()


def test_aggregates():
    v = jnp.arange(1.0, 11.0)
    assert float(hj.aggregate(v, "mean")) == pytest.approx(5.5)
    assert float(hj.aggregate(v, "cvar", level=0.8)) == pytest.approx(9.5)  # worst 2 of 10
    sm = float(hj.aggregate(v, "smoothmax", temperature=0.5))
    assert 5.5 < sm <= 10.0
    assert float(hj.aggregate(v, "smoothmax", temperature=1e-3)) == pytest.approx(
        10.0 - 1e-3 * np.log(10), rel=1e-6
    )
    # the weights of the cases' gradients: the derivative of the aggregate
    np.testing.assert_allclose(hj.aggregate_weights(v, "mean", 0.9), np.full(10, 0.1))
    w = np.asarray(hj.aggregate_weights(v, "cvar", 0.8))
    np.testing.assert_allclose(w, [0] * 8 + [0.5, 0.5])


def test_tuning_file_is_validated():
    opts, study = parse_tuning(STUDY)
    assert opts["train_cases"] >= 128
    assert study.n_points == 2  # both readings of "switched on"
    with pytest.raises(ValueError, match="tuning.stepz: unknown key"):
        parse_tuning(STUDY + "stepz = 3\n")
    with pytest.raises(ValueError, match="tuning.step_size"):
        parse_tuning(STUDY.replace("step_size = 0.5", "step_size = -1.0"))
    with pytest.raises(ValueError, match="tuning.learning_rate: unknown key"):
        parse_tuning(STUDY + "learning_rate = 0.1\n")
    with pytest.raises(ValueError, match="tuning.tune"):
        parse_tuning(STUDY.replace('tune = ["gamma",', 'tune = ["lambda",'))
    with pytest.raises(ValueError, match="tuning.budget_s must lie in \\(0.0, inf\\)"):
        parse_tuning(STUDY.replace("budget_s = 300.0", "budget_s = 0.0"))
    with pytest.raises(ValueError, match="tuning.methods"):
        parse_tuning(STUDY.replace('methods = ["gradient",', 'methods = ["adam",'))
    with pytest.raises(ValueError, match="no \\[tuning\\] table"):
        parse_tuning(STUDY.split("[tuning]")[0])
    with pytest.raises(ValueError, match="tuning.method_seed"):
        parse_tuning(STUDY.replace("[tuning]\n", "[tuning]\nmethod_seed = -1\n"))
    assert parse_tuning(STUDY)[0]["method_seed"] is None  # the study's seed
    with pytest.raises(ValueError, match="tuning.chattering_correction must lie in"):
        parse_tuning(STUDY.replace("chattering_correction = 0.998", "chattering_correction = 1.5"))
    assert parse_tuning(STUDY)[0]["chattering_correction"] == 0.998
    with pytest.raises(ValueError, match="tuning.hybrid_sigma must lie in \\(0.0, inf\\)"):
        parse_tuning(STUDY.replace("hybrid_sigma = 0.1", "hybrid_sigma = 0.0"))


def test_study_batch_joins_both_readings_and_splits_evenly():
    opts, study = parse_tuning(STUDY)
    idx = hj.split_indices(study, 8)
    np.testing.assert_array_equal(idx, [0, 1, 2, 3, study.cases, study.cases + 1,
                                        study.cases + 2, study.cases + 3])  # fmt: skip
    loop, cases, config = hj.study_batch(study, idx)
    delayed = np.asarray(cases.disturbance.terms[0].delayed)[:, 0]
    np.testing.assert_array_equal(delayed, [0, 0, 0, 0, 1, 1, 1, 1])
    assert config.log_every == 1 and config.dt == 1e-3
    with pytest.raises(ValueError, match="cannot be split evenly"):
        hj.split_indices(study, 7)


def _probe(x):
    return x + 1.0


MASK = hj.tune_mask(filter_time_constant=True)
"""The gains the in-process gradient tests tune (13; one mask, so that they share programs)."""


@pytest.fixture(scope="module")
def small_problem():
    cases = hj.stack_cases([hj.paper_case("b"), hj.paper_case("c")])
    cfg = hj.SimulationConfig(dt=2e-3, duration=1.0, log_every=1)
    weights = hj.ObjectiveWeights(settle=0.2, chattering=1e-4, estimation=1.0)
    return cases, cfg, weights


def test_relative_surrogate_reproduces_the_exact_loop(small_problem):
    """The surrogate with relative widths (the sign exact) has the exact loop's chattering
    and tracking to a fraction of a percent; the absolute smoothing of every level, the sign
    included, loses most of the chattering (why the old gradient tuning diverged)."""
    cases, _, _ = small_problem
    cfg = hj.SimulationConfig(dt=1e-3, duration=2.0, log_every=1)  # the tuning studies' step
    loop = hj.paper_loop()
    g = hj.TunableGains.paper()

    def metrics(c, mode):
        lp = g.apply(loop, c, mode)
        return jax.jit(lambda cs: hj.batch_metrics(lp, cs, cfg, 0.2, 50, False))(cases)

    exact = metrics(0.0, "relative")
    rel = metrics(100.0, "relative")
    wide = metrics(1000.0, "relative")  # the many-parameter study's width
    ab = metrics(1e-2, "absolute")
    np.testing.assert_allclose(rel.chattering, exact.chattering, rtol=5e-3)
    np.testing.assert_allclose(rel.mse_tracking, exact.mse_tracking, rtol=5e-3)
    np.testing.assert_allclose(wide.chattering, exact.chattering, rtol=1.5e-2)
    np.testing.assert_allclose(wide.mse_tracking, exact.mse_tracking, rtol=1e-3)
    # the former surrogate: 40 % of the chattering after 2 s (16 % over the 8 s of the study)
    assert np.all(np.asarray(ab.chattering) < 0.5 * np.asarray(exact.chattering))


def test_reverse_gradient_matches_central_differences(small_problem):
    """The per-case reverse-mode gradient of the surrogate objective (the FO estimate, in
    the program `tune_gradient` runs: the test below reuses its compilation) against central
    differences of the same objective: the error falls at second order until rounding, and
    the per-case rows sum to the gradient of the mean."""
    from hosmjax._tuning import _case_gradients_program, _compiled

    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    params, frozen = eqx.partition(hj.TunableGains.paper(), MASK)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jnp.full(2, 0.5, dtype=jnp.float64)  # strongly typed, as the tuner's weights
    fo = _compiled(_case_gradients_program)(tuner, params, frozen, flat, cases, w)
    grads = {"objective": np.asarray(jnp.mean(fo["rows"], 0)),
             "chattering": np.asarray(jnp.mean(fo["chattering_rows"], 0))}  # fmt: skip

    def terms(v):
        j, m = tuner.objectives(eqx.combine(unravel(v), frozen), cases, smooth=True)
        return jnp.stack([jnp.mean(j), jnp.mean(m.chattering)])

    f = jax.jit(terms)
    np.testing.assert_allclose(f(flat), [jnp.mean(fo["values"]), jnp.mean(fo["chattering"])],
                               rtol=1e-12)  # fmt: skip
    steps = (1e-4, 1e-5, 1e-6)
    idx = (0, 3, 4, 6, 7, 12)  # gamma_1, gamma_4, alpha_1, the filter, both polynomials
    # both terms' central differences from one pair of evaluations per index and step
    fd = {(i, h): np.asarray(f(flat.at[i].add(h)) - f(flat.at[i].add(-h))) / (2 * h)
          for i in idx for h in steps}  # fmt: skip
    for k, name in enumerate(grads):
        for i in idx:
            errs = [abs(float(fd[i, h][k]) / grads[name][i] - 1.0) for h in steps]
            assert errs[-1] < 1e-5, (name, i, errs)
            # second order until the rounding floor (about 1e-7 here)
            assert errs[1] < max(errs[0] / 30, 1e-6), (name, i, errs)
            assert errs[2] < max(errs[1] / 30, 1e-6), (name, i, errs)


_SHARDED = """
import equinox as eqx, jax, jax.flatten_util, jax.numpy as jnp, numpy as np
import hosmjax as hj
jax.config.update("jax_enable_x64", True)
assert jax.local_device_count() == 2
cases = hj.stack_cases([hj.paper_case(s) for s in "bcab"])
cfg = hj.SimulationConfig(dt=2e-3, duration=0.2, log_every=1)
weights = hj.ObjectiveWeights(settle=0.05, chattering_limit=700.0)
tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights)
params, frozen = eqx.partition(hj.TunableGains.paper(), hj.tune_mask())
flat, unravel = jax.flatten_util.ravel_pytree(params)
w = jnp.full(4, 0.25)
sharded = hj.shard_cases(cases)
assert len(jax.tree_util.tree_leaves(sharded)[0].sharding.device_set) == 2
three = hj.stack_cases([hj.paper_case("a")] * 3)
assert hj.shard_cases(three) is three  # two devices do not divide three cases: left as is
exact = eqx.filter_jit(lambda v, c: tuner.exact_loss(eqx.combine(unravel(v), frozen), c))
grad = eqx.filter_jit(lambda v, c: tuner.case_gradients(v, unravel, frozen, c, w))
one, two = (exact(flat, c) for c in (cases, sharded))
np.testing.assert_allclose(two, one, rtol=1e-13)
g1, g2 = grad(flat, cases), grad(flat, sharded)
for k in ("values", "rows", "chattering", "chattering_rows"):
    np.testing.assert_allclose(g2[k], g1[k], rtol=1e-10, atol=1e-14 * np.abs(g1[k]).max())

# tuning over the sharded batch compiles each program once: the iterate, the optimiser's
# state and the gradient coming back from a sharded program are fed back without a new
# compilation
from tests.small_studies import compilations
marks = []
with compilations() as compiled:
    _, history = hj.tune_gradient(tuner, hj.TunableGains.paper(), sharded, sharded, steps=3,
                                  callback=lambda row: marks.append(len(compiled)))
assert [r["accepted"] for r in history[1:3]] == [True, True], history
first = [n for n in compiled[: marks[1]] if n.endswith("_program")]
assert {"_case_gradients_program", "_estimate_program", "_update_program",
        "_case_values_program"} <= set(first), first
again = [n for n in compiled[marks[1]:] if n.endswith("_program")]
assert not again, again
print("ok")
"""


@pytest.mark.slow  # compiles every tuning program twice, for one device and for two
def test_sharded_batches_give_the_unsharded_objective_and_gradients(tmp_path):
    """Batches laid out over two host devices (`shard_cases`, what `tuning_problem` does)
    give the exact objective and the per-case gradients of the same batch on one device,
    and tuning over them compiles each of its programs once."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", _SHARDED], env=env, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


@pytest.mark.slow  # the gradient compiled twice, in both modes
def test_reverse_mode_equals_forward_mode(small_problem):
    cases, cfg, weights = small_problem
    params, frozen = eqx.partition(hj.TunableGains.paper(), hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jnp.full(2, 0.5)
    out = {}
    for mode in ("forward", "reverse"):
        tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50, mode=mode)
        out[mode] = eqx.filter_jit(tuner.case_gradients)(flat, unravel, frozen, cases, w)
    for k in ("values", "chattering"):
        np.testing.assert_allclose(out["forward"][k], out["reverse"][k], rtol=1e-12)
    for k in ("rows", "chattering_rows"):
        np.testing.assert_allclose(out["forward"][k], out["reverse"][k], rtol=1e-8, atol=1e-12)


def test_zeroth_order_samples_are_antithetic_differences(small_problem):
    """Each case's ZO sample is the central difference of its own exact objective along its
    own direction (an independent evaluation, case by case)."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    params, frozen = eqx.partition(hj.TunableGains.paper(), hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    sigma = 0.05
    z = jax.jit(lambda v, k: hj.zeroth_order_samples(tuner, v, unravel, frozen, cases, k, sigma)
                )(flat, jax.random.PRNGKey(3))  # fmt: skip
    assert bool(jnp.all(z["ok"]))

    @jax.jit
    def exact(v, c):
        j, m = tuner.objectives(eqx.combine(unravel(v), frozen), c)
        return j[0], m.chattering[0]

    for i in range(2):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i : i + 1], cases)
        (jp, tp), (jm, tm) = exact(flat + sigma * z["delta"][i], one), exact(
            flat - sigma * z["delta"][i], one)  # fmt: skip
        assert float(z["u"][i]) == pytest.approx(float(jp - jm) / (2 * sigma), rel=1e-10)
        assert float(z["u_chattering"][i]) == pytest.approx(float(tp - tm) / (2 * sigma),
                                                            rel=1e-10)  # fmt: skip
        assert float(z["centre"][i]) == pytest.approx(float(jp + jm) / 2, rel=1e-12)


def test_projected_direction_slides_along_the_chattering_limit():
    """Near the limit, a gradient whose descent would raise the chattering loses that
    component (the step stays on the limit's tangent); far below, it is left as it is; beyond
    the limit, the penalty's gradient pushes back."""
    w = hj.ObjectiveWeights(chattering_limit=100.0, chattering_penalty=1.0)
    g = jnp.asarray([1.0, -1.0])  # descent direction (-1, 1)
    n = jnp.asarray([0.0, 2.0])  # the chattering grows along +y: descent would raise it
    d, projected = hj.projected_direction(g, n, jnp.asarray(99.0), w)
    assert bool(projected)
    np.testing.assert_allclose(d, [1.0, 0.0])
    d, projected = hj.projected_direction(g, n, jnp.asarray(50.0), w)
    assert not bool(projected)
    np.testing.assert_allclose(d, g)
    d, _ = hj.projected_direction(g, n, jnp.asarray(110.0), w)
    np.testing.assert_allclose(d, [1.0, 2 * 0.1 / 100.0 * 2.0])
    # a descent that lowers the chattering is never projected
    d, projected = hj.projected_direction(-g, n, jnp.asarray(99.0), w)
    assert not bool(projected)
    # the restoration tilts a projected step back from the limit, in proportion to the depth
    # of the ratio into the margin (0.99 is halfway into the 2 % margin)
    d, projected = hj.projected_direction(g, n, jnp.asarray(99.0), w, restore=0.5)
    assert bool(projected)
    np.testing.assert_allclose(d, [1.0, 0.5 * 0.5 * 1.0], rtol=1e-12)
    assert float(jnp.dot(-d, n)) < 0.0 < float(jnp.dot(-d, -g))  # lowers both
    d, _ = hj.projected_direction(g, n, jnp.asarray(97.0), w, restore=0.5)  # outside the margin
    np.testing.assert_allclose(d, g)


def test_chattering_correction_is_a_newton_step_onto_the_limit(small_problem):
    """A trial design above the chattering target is moved back along the chattering gradient
    (here from central differences of the exact loop) by one Newton step: the exact chattering
    there is at the target to second order in the overshoot, and the line search's value is
    the exact objective of the moved design; below the target, or with the target at 0,
    nothing moves."""
    from hosmjax._tuning import (
        _case_values_program,
        _combine,
        _compiled,
        _corrected_design,
        _corrected_value,
    )

    cases, cfg, _ = small_problem
    weights = hj.ObjectiveWeights(settle=0.2, chattering_limit=1.0, chattering_penalty=1.0)
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights)
    paper = hj.TunableGains.paper()
    template, frozen = eqx.partition(paper, hj.tune_mask())
    v0 = jax.flatten_util.ravel_pytree(template)[0]
    d = v0.shape[0]

    @jax.jit
    def evaluate(rows):  # each design's exact per-case objectives and mean chattering
        designs = jax.vmap(lambda r: _combine(template, frozen, r))(jnp.repeat(rows, 2, axis=0))
        j, tv = tuner.exact_objectives(designs, jax.tree_util.tree_map(
            lambda x: jnp.tile(x, (rows.shape[0],) + (1,) * (x.ndim - 1)), cases))
        return j.reshape(rows.shape[0], 2), tv.reshape(rows.shape[0], 2)

    h = 1e-3
    e = jnp.eye(d)
    rows = jnp.concatenate([v0 + h * e, v0 - h * e, v0[None]])
    tv = evaluate(rows)[1].mean(1)
    n = (tv[:d] - tv[d : 2 * d]) / (2 * h)
    tv0 = float(tv[-1])

    def exact_at(v):  # one design's exact batch objective and chattering, in the rows' program
        j, tv = evaluate(rows.at[0].set(v))
        return float(tuner.batch(j[0], tv[0])), float(tv[0].mean())

    v1 = v0 + 0.05 * n / jnp.linalg.norm(n)  # a step up the chattering
    exact_1, tv1 = exact_at(v1)
    target = jnp.asarray(0.5 * (tv0 + tv1))
    def values(u):  # the line search's exact evaluations: the run's own program
        return _compiled(_case_values_program)(tuner, template, frozen, u, cases)[1:]

    got, tv_c = _corrected_value(values, v1, n, target)
    moved = _corrected_design(v1, tv1, n, target)
    assert float(jnp.linalg.norm(moved - v1)) > 0
    exact_m, exact_c = exact_at(moved)
    assert float(tv_c) == pytest.approx(exact_c, rel=1e-12)
    assert abs(exact_c - float(target)) < 0.1 * abs(tv1 - float(target))  # Newton: 2nd order
    assert float(got) == pytest.approx(exact_m, rel=1e-12)
    for t in (jnp.asarray(tv1 + 1.0), jnp.asarray(0.0)):  # below the target, or no target
        got, tv_c = _corrected_value(values, v1, n, t)
        assert float(tv_c) == pytest.approx(tv1, rel=1e-12)
        assert float(got) == pytest.approx(exact_1, rel=1e-12)
        assert _corrected_design(v1, tv1, n, t) is v1


def test_clip_rows_bounds_an_exploding_case_and_keeps_the_rest():
    """One case's pathwise gradient blown up (or non-finite) sets the mean's direction alone;
    clipped to `clip` times the median norm, it is bounded and the other rows are unchanged."""
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(9, 5))
    rows[2] *= 1e70
    rows[5, 1] = np.nan
    out, n = hj.clip_rows(jnp.asarray(rows), 10.0)
    norms = np.linalg.norm(rows, axis=1)
    med = np.median(np.delete(norms, 5))
    np.testing.assert_allclose(np.linalg.norm(out[2]), 10.0 * med, rtol=1e-12)
    np.testing.assert_allclose(out[2] / np.linalg.norm(out[2]), rows[2] / norms[2], rtol=1e-12)
    np.testing.assert_array_equal(out[5], 0.0)
    keep = [0, 1, 3, 4, 6, 7, 8]
    np.testing.assert_array_equal(out[np.array(keep)], rows[keep])
    assert int(n) == 2
    same, n0 = hj.clip_rows(jnp.asarray(rows[keep]), 10.0)
    np.testing.assert_array_equal(same, rows[keep])
    assert int(n0) == 0


def test_blend_weights_by_variance_and_detects_bias():
    """The alpha-order blend on synthetic per-case samples with a known gradient: unbiased
    independent estimates get inverse-variance weights; a biased first-order estimate is
    weighted down; the blend's error is below both estimates' when both are unbiased."""
    rng = np.random.default_rng(0)
    # many dimensions: the estimated squared bias is a chi-square of d degrees of freedom
    # about zero, d = 1000 keeps its spread within 5 % of the noise
    n, d = 4000, 1000
    g = rng.normal(size=d)
    fo = g + 0.5 * rng.normal(size=(n, d))  # variance 0.25 per component
    zo = g + 1.0 * rng.normal(size=(n, d))  # variance 1
    est, info = hj.blend(jnp.asarray(fo), jnp.asarray(zo))
    assert float(info["alpha"]) == pytest.approx(1.0 / 1.25, abs=0.06)  # 1 / (0.25 + 1)
    err = np.linalg.norm(np.asarray(est) - g)
    assert err < np.linalg.norm(fo.mean(0) - g) * 1.1
    biased = fo + 0.2  # a bias far beyond the noise of the difference (0.018 per component)
    _, info_b = hj.blend(jnp.asarray(biased), jnp.asarray(zo))
    assert float(info_b["alpha"]) < 0.05
    assert float(info_b["bias2"]) == pytest.approx(d * 0.04, rel=0.1)


def test_gradient_tuning_never_raises_the_exact_training_objective(small_problem):
    """Across accepted steps the exact training objective falls (the line search's value is
    the exact loop's); the returned gains are the best validated ones, evaluated exactly."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    marks = []
    with compilations() as compiled:
        jax.jit(_probe)(jnp.zeros(3))  # a program compiled here: the log is read
        best, history = hj.tune_gradient(
            tuner, paper, cases, cases, steps=3, mask=MASK,
            callback=lambda row: marks.append(len(compiled)),
        )  # fmt: skip
    exact = eqx.filter_jit(tuner.exact_loss)
    train = [r["train"] for r in history]
    assert np.all(np.diff(train) <= 0.0), train
    assert train[-1] < train[0]
    accepted = [r for r in history[1:] if r["accepted"]]
    assert accepted, history
    valid = [r["valid"] for r in history if "valid" in r]
    assert float(exact(best, cases)) == pytest.approx(min(valid), rel=1e-12)
    # each program is compiled by the first iteration at the latest (`marks[1]`, its record;
    # the other tests of this file may have compiled them already) and never again: the
    # iterate, the optimiser's state and the gradient are fed back in the placement and
    # types they were compiled for
    assert "_probe" in compiled[: marks[0]] and len(marks) == len(history), (compiled, marks)
    again = [n for n in compiled[marks[1] :] if n.endswith("_program")]
    assert not again, compiled
    # the line search's values come from the run's one program of the exact loop, called
    # back from the line search's program: under the caller's settings, not compiled again
    assert compiled.count("_case_values_program") <= 1, compiled


@pytest.mark.slow  # a second set of programs: the zeroth-order estimate and the blend
def test_blended_gradient_tuning_never_raises_the_exact_training_objective(small_problem):
    """The alpha-order blend of first- and zeroth-order estimates: its weight a convex one,
    and the exact training objective never rises across its accepted steps either."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    _, hist_blend = hj.tune_gradient(tuner, hj.TunableGains.paper(), cases, cases, steps=2,
                                     estimator="blend")  # fmt: skip
    for r in hist_blend[1:]:
        assert 0.0 <= r["alpha"] <= 1.0
    assert np.all(np.diff([r["train"] for r in hist_blend]) <= 0.0)


def test_a_failing_first_order_gradient_is_reused_and_backed_off(small_problem):
    """Where the FO direction does not lower the exact loop (here every step is taken uphill,
    so that every line search fails), it is computed once at the design and reused, and after
    two failed line searches along it the iterations take the ZO estimate: one, then two
    before the FO gradient is tried again, doubling while it keeps failing."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    uphill = optax.normalize_by_update_norm(0.5)
    _, history = hj.tune_gradient(tuner, hj.TunableGains.paper(), cases, cases, steps=7,
                                  optimizer=uphill, mask=MASK)  # fmt: skip
    rows = history[1:]
    assert [r["estimator"] for r in rows] == ["first", "first", "zeroth", "first", "zeroth",
                                              "zeroth", "first"]  # fmt: skip
    assert not any(r["accepted"] or r["exploded"] for r in rows)
    assert all(r["train"] == history[0]["train"] for r in rows)
    first = [r for r in rows if r["estimator"] == "first"]
    assert len({(r["norm_first"], r["smooth_value"]) for r in first}) == 1  # computed once
    # the line search went on from its shortened step along the reused gradient
    assert first[1]["step_scale"] < first[0]["step_scale"]



def test_hybrid_goes_on_with_cma_es_where_the_gradient_stalls(small_problem, tmp_path):
    """`tune_hybrid`: the gradient phase ends at the first back-off of its FO gradient (here
    every step is taken uphill: two failed line searches), CMA-ES goes on from its best
    validated design, the second phase's wall time and simulations counted on from the
    first's; the result is the best validated design of the whole run, and a run interrupted
    in its CMA-ES phase resumes to the same result and history."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    kw = dict(steps=7, generations=2, popsize=4, mask=MASK,
              optimizer=optax.normalize_by_update_norm(0.5))  # fmt: skip
    best, history = hj.tune_hybrid(tuner, paper, cases, cases, **kw)
    phases = [r["phase"] for r in history]
    assert phases == ["gradient"] * 3 + ["cma"] * 3, history
    grad, cma = history[:3], history[3:]
    assert grad[-1]["stalled"] and not any(r.get("stalled") for r in grad[:-1])
    assert [r["step"] for r in cma] == [0, 1, 2]
    walls, sims = [r["wall"] for r in history], [r["sims"] for r in history]
    assert np.all(np.diff(walls) > 0) and np.all(np.diff(sims) > 0)
    # CMA-ES starts from the gradient phase's best validated design (the paper's here)
    assert cma[0]["train"] == grad[0]["train"] and cma[0]["valid"] == grad[0]["valid"]
    exact = eqx.filter_jit(tuner.exact_loss)
    valid = [r["valid"] for r in history if "valid" in r]
    assert float(exact(best, cases)) == pytest.approx(min(valid), rel=1e-12)
    # interrupted at the second generation, resumed from the two phases' checkpoints
    ckpt = tmp_path / "hybrid.pkl"
    stop = lambda row: _Interrupt(2)(row) if row["phase"] == "cma" else None  # noqa: E731
    with pytest.raises(KeyboardInterrupt):
        hj.tune_hybrid(tuner, paper, cases, cases, checkpoint=ckpt, callback=stop, **kw)
    assert (tmp_path / "hybrid.gradient.pkl").exists() and (tmp_path / "hybrid.cma.pkl").exists()
    got, hist = hj.tune_hybrid(tuner, paper, cases, cases, checkpoint=ckpt, **kw)
    strip = lambda h: [{k: v for k, v in r.items() if k != "wall"} for r in h]  # noqa: E731
    assert json.dumps(strip(hist)) == json.dumps(strip(history))
    assert eqx.tree_equal(got, best)
    with pytest.raises(ValueError, match="budget_s or steps"):
        hj.tune_hybrid(tuner, paper, cases, cases, steps=None)


def test_an_interrupt_inside_the_line_search_is_raised_as_itself(small_problem, tmp_path,
                                                                 monkeypatch):  # fmt: skip
    """Ctrl-C while the line search simulates (its values are computed in a callback from
    the line search's program, where XLA would turn any exception into its runtime error)
    reaches the caller as `KeyboardInterrupt`, after no further simulation; the run resumed
    from its checkpoint ends with the history and gains of an uninterrupted one."""
    from hosmjax._tuning import _Evaluator

    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    kw = dict(steps=2, mask=MASK)
    ref_best, ref = hj.tune_gradient(tuner, paper, cases, cases, **kw)
    train_values = _Evaluator.train_values
    calls = []

    def interrupted(self, v):
        calls.append(None)
        if len(calls) == 2:  # the first line search's first trial (the start's is the first)
            raise KeyboardInterrupt
        return train_values(self, v)

    ckpt = tmp_path / "checkpoint.pkl"
    with monkeypatch.context() as m:
        m.setattr(_Evaluator, "train_values", interrupted)
        with pytest.raises(KeyboardInterrupt):
            hj.tune_gradient(tuner, paper, cases, cases, checkpoint=ckpt, **kw)
    assert len(calls) == 2  # the line search's later trials simulated nothing
    best, history = hj.tune_gradient(tuner, paper, cases, cases, checkpoint=ckpt, **kw)
    drop = ("wall",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in history] == [
        {k: v for k, v in r.items() if k not in drop} for r in ref]  # fmt: skip
    assert eqx.tree_equal(best, ref_best)

def test_cma_and_random_search_keep_the_best_validated_gains(small_problem):
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    exact = eqx.filter_jit(tuner.exact_loss)
    start = float(exact(paper, cases))
    for tune, kw in ((hj.tune_cma, dict(generations=2, popsize=4)),
                     (hj.tune_random, dict(batches=2, batch_size=3))):  # fmt: skip
        best, history = tune(tuner, paper, cases, cases, **kw)
        valid = [r["valid"] for r in history if "valid" in r]
        assert valid[0] == pytest.approx(start, rel=1e-12)
        assert float(exact(best, cases)) == pytest.approx(min(valid), rel=1e-12)
        assert len(history) == 3


def test_failing_candidates_are_recorded_never_nan(small_problem):
    """Candidates far outside the useful range make the loop fail: they are scored by the
    failure penalty (or as infinite) and counted, and no NaN reaches the returned gains."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    best, history = hj.tune_random(tuner, paper, cases, cases, batches=1, batch_size=4,
                                   sigma=8.0)  # fmt: skip
    assert np.all(np.isfinite(jax.flatten_util.ravel_pytree(best)[0]))
    params, frozen = eqx.partition(paper, hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    wild = eqx.combine(unravel(flat + 12.0), frozen)  # gains e^12 times the paper's
    j, m = eqx.filter_jit(lambda g, c: tuner.objectives(g, c))(wild, cases)
    assert np.all(np.asarray(m.failed))
    assert np.all(np.asarray(j) >= weights.failure * 0.9)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        hj.tune_gradient(tuner, paper, cases, cases, steps=0)
    with pytest.raises(ValueError, match="budget_s must be > 0"):
        hj.tune_cma(tuner, paper, cases, cases, budget_s=0.0)


def test_tune_command_rejects_bad_arguments(tmp_path, capsys):
    from hosmjax._cli import main

    for argv, msg in ((["--steps", "0"], "--steps must be >= 1"),
                      (["--budget", "0"], "--budget must be > 0"),
                      (["--steps", "-3"], "--steps must be >= 1")):  # fmt: skip
        assert main(["tune", "sweeps/tuning.toml", "--out", str(tmp_path / "t"), *argv]) == 2
        assert msg in capsys.readouterr().err
    assert main(["tune", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "t")]) == 2
    assert "cannot read the tuning file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(STUDY.replace("budget_s = 300.0", "budget_s = 0.0"))
    assert main(["tune", str(bad), "--out", str(tmp_path / "t")]) == 2
    assert "tuning.budget_s must lie in" in capsys.readouterr().err


def test_tuning_problem_on_a_plant_of_ones_own(tmp_path):
    """`tuning_problem(plant=)` builds every batch on a true plant of one's own
    (`small_studies.ActuatorLoss`): at full efficiency the exact objectives and the paper's
    chattering are the quadrotor's to rounding, at 60 % efficiency they are others, on the
    same sampled cases."""
    from small_studies import ActuatorLoss

    from tests.test_cli import _tiny_tuning

    path = _tiny_tuning(tmp_path)

    def loss(efficiency):
        return lambda quadrotor, inputs: ActuatorLoss(inner=quadrotor,
                                                      efficiency=jnp.asarray(efficiency))

    problems = {e: hj.tuning_problem(path, plant=None if e is None else loss(e))
                for e in (None, 1.0, 0.6)}  # fmt: skip
    for e in (1.0, 0.6):
        for batch in ("train", "valid", "test"):
            plant = getattr(problems[e], batch).plant
            assert isinstance(plant, ActuatorLoss), batch
            np.testing.assert_array_equal(plant.inner.params.m,
                                          getattr(problems[None], batch).plant.params.m)
    tuner = problems[None].tuner()
    exact = eqx.filter_jit(lambda g, c: tuner.exact_objectives(g, c, batched=False)[0])
    ref, full, weak = (np.asarray(exact(problems[e].start, problems[e].train))
                       for e in (None, 1.0, 0.6))  # fmt: skip
    assert np.all(np.isfinite(weak)) and np.all(ref > 0)
    np.testing.assert_allclose(full, ref, rtol=1e-8)
    np.testing.assert_allclose(problems[1.0].paper_chattering, problems[None].paper_chattering,
                               rtol=1e-8)  # fmt: skip
    assert np.all(np.abs(weak / ref - 1) > 1e-3)  # 0.3 s: the weaker torques barely show
    assert abs(problems[0.6].paper_chattering / problems[None].paper_chattering - 1) > 1e-3


def test_method_seed_seeds_every_method_and_leaves_the_cases(tmp_path, monkeypatch):
    """`tuning.method_seed` is the seed every method is given (by default the study's), so
    that a comparison can be repeated with other random streams on the same sampled cases."""
    from tests.test_cli import _tiny_tuning

    path = _tiny_tuning(tmp_path)
    seeded = tmp_path / "seeded.toml"
    seeded.write_text(path.read_text().replace("[tuning]\n", "[tuning]\nmethod_seed = 11\n"))

    class Seen(Exception):
        pass

    def method(*args, seed, **kwargs):
        raise Seen(seed)

    for name in ("tune_gradient", "tune_cma", "tune_random"):
        monkeypatch.setattr(f"hosmjax._tuning.{name}", method)
    masses = {}
    for p, expected in ((path, 7), (seeded, 11)):  # sweeps/tuning.toml: seed = 7
        with pytest.raises(Seen) as seen:
            hj.run_tuning(p, tmp_path / p.stem, progress=False)
        assert seen.value.args == (expected,)
        problem = hj.tuning_problem(p)
        masses[expected] = [np.asarray(getattr(problem, b).plant.params.m)
                            for b in ("train", "valid", "test")]  # fmt: skip
    for a, b in zip(masses[7], masses[11], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow  # about 100 s of compilation on two cores
def test_run_tuning_writes_every_method_as_it_finishes(tmp_path):
    """The whole study on a tiny file: one gradient step, one CMA-ES generation, one random
    batch; every method's gains and history are on disk, the held-out table has every design,
    and the gains read back give finite, positive observer gains."""
    from tests.test_cli import _tiny_tuning

    text = _tiny_tuning(tmp_path).read_text().replace("budget_s = 300.0", "budget_s = 0.001")
    assert "budget_s = 0.001" in text
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    out = tmp_path / "out"
    summary = hj.run_tuning(path, out, progress=False, cma_popsize=4, random_batch=2)
    for m in ("gradient", "cma", "random"):
        hist = json.loads((out / f"history_{m}.json").read_text())
        assert len(hist) >= 2 and hist[0]["step"] == 0  # the start and at least one iteration
        g = hj.load_gains(out / f"gains_{m}.json")
        assert np.all(np.isfinite(g.position_gains)) and np.all(g.position_gains > 0)
    assert [r["design"] for r in summary["held_out"]] == ["paper", "gradient", "cma", "random"]
    assert (out / "comparison.md").is_file() and (out / "convergence.png").is_file()


class _Interrupt:
    """A callback that raises KeyboardInterrupt (Ctrl-C) when the row of iteration `at` is
    recorded: the checkpoint then holds the state after iteration `at - 1`."""

    def __init__(self, at):
        self.at = at

    def __call__(self, row):
        if row["step"] == self.at:
            raise KeyboardInterrupt


def test_interrupted_tuning_resumes_to_the_same_result(small_problem, tmp_path):
    """Each method, interrupted after its first iteration and continued from its checkpoint,
    ends with the gains and the history of an uninterrupted run, bit for bit (wall times
    aside); a finished checkpoint returns its result at once, and a checkpoint of another run
    is refused."""
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, segment=50)
    paper = hj.TunableGains.paper()
    runs = ((hj.tune_gradient, dict(steps=3, mask=MASK)),
            (hj.tune_cma, dict(generations=3, popsize=4)),
            (hj.tune_random, dict(batches=3, batch_size=2)))  # fmt: skip
    for tune, kw in runs:
        ref, ref_hist = tune(tuner, paper, cases, cases, **kw)
        ckpt = tmp_path / f"{tune.__name__}.pkl"
        with pytest.raises(KeyboardInterrupt):
            tune(tuner, paper, cases, cases, checkpoint=ckpt, callback=_Interrupt(2), **kw)
        assert ckpt.exists() and not ckpt.with_name(ckpt.name + ".partial").exists()
        got, hist = tune(tuner, paper, cases, cases, checkpoint=ckpt, **kw)
        flat = lambda g: np.asarray(jax.flatten_util.ravel_pytree(g)[0])  # noqa: E731
        np.testing.assert_array_equal(flat(got), flat(ref))
        strip = lambda h: [{k: v for k, v in r.items() if k != "wall"} for r in h]  # noqa: E731
        assert json.dumps(strip(hist)) == json.dumps(strip(ref_hist)), tune.__name__
        # finished: the same result again, without another iteration
        again, hist2 = tune(tuner, paper, cases, cases, checkpoint=ckpt, **kw)
        np.testing.assert_array_equal(flat(again), flat(ref))
        assert len(hist2) == len(hist)
    with pytest.raises(ValueError, match="checkpoint .* of another run"):
        hj.tune_random(tuner, paper, cases, cases, checkpoint=tmp_path / "tune_cma.pkl",
                       batches=1)  # fmt: skip


def test_front_labels_each_design_once():
    """A method that ends on the same design at two budgets gets one label naming both (two
    labels drawn over each other read as another number); every budget is named."""
    from hosmjax._tuning import front_figure

    def point(ratio, random_tv):
        rows = [{"design": "paper", "chattering_ratio": 1.0, "rms_p95": 0.07},
                {"design": "gradient", "chattering_ratio": ratio, "rms_p95": 0.01 / ratio},
                {"design": "random", "chattering_ratio": random_tv, "rms_p95": 0.04}]  # fmt: skip
        return {"ratio": ratio, "held_out": rows}

    fig = front_figure([point(1.0, 0.65), point(1.5, 1.465), point(2.0, 1.465)])
    texts = [t.get_text() for t in fig.axes[0].texts]
    # the gradient's three designs, and random search's two: budgets 1.5 and 2 share one
    assert sorted(texts) == sorted(["1", "1.5", "2", "1", "1.5, 2"]), texts
