"""Gain tuning: parameterisation, aggregation, configuration, and AD gradients of the
smoothed closed-loop objective against finite differences."""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj
from hosmjax._tuning import parse_tuning


def test_paper_gains_give_the_paper_design():
    g = hj.TunableGains.paper()
    loop = g.apply(hj.paper_loop())
    np.testing.assert_allclose(loop.controller.position, [625.0, 500.0, 150.0, 20.0], rtol=1e-12)
    np.testing.assert_allclose(loop.controller.yaw, [25.0, 10.0], rtol=1e-12)
    np.testing.assert_allclose(loop.observer.gamma, [3.0, 2.5, 1.5, 1.5], rtol=1e-14)
    np.testing.assert_allclose(loop.observer.alpha, [1.1, 1.1], rtol=1e-14)
    back = hj.TunableGains.from_dict(g.to_dict())
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(back), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14)


def test_every_candidate_is_hurwitz_and_positive():
    rng = np.random.default_rng(0)
    g = hj.TunableGains.paper()
    flat, unravel = jax.flatten_util.ravel_pytree(g)
    for _ in range(20):
        cand = unravel(flat + jnp.asarray(rng.normal(scale=2.0, size=flat.shape)))
        loop = cand.apply(hj.paper_loop())
        for coeffs in (np.asarray(loop.controller.position), np.asarray(loop.controller.yaw)):
            roots = np.roots(np.concatenate([[1.0], coeffs[::-1]]))
            assert np.all(roots.real < 0)
        assert np.all(np.asarray(loop.observer.gamma) > 0)


def test_bad_gains_rejected_with_name():
    with pytest.raises(ValueError, match="position_poles"):
        hj.TunableGains.from_values(position_poles=(-1.0, -2.0, 3.0, -1.0))
    with pytest.raises(ValueError, match="gamma"):
        hj.TunableGains.from_values(gamma=(1.0, -1.0, 1.0, 1.0))


def test_aggregates():
    v = jnp.arange(1.0, 11.0)
    assert float(hj.aggregate(v, "mean")) == pytest.approx(5.5)
    assert float(hj.aggregate(v, "cvar", level=0.8)) == pytest.approx(9.5)  # worst 2 of 10
    sm = float(hj.aggregate(v, "smoothmax", temperature=0.5))
    assert 5.5 < sm <= 10.0
    assert float(hj.aggregate(v, "smoothmax", temperature=1e-3)) == pytest.approx(
        10.0 - 1e-3 * np.log(10), rel=1e-6
    )


def test_tuning_file_is_validated():
    text = open("sweeps/tuning.toml").read()
    opts, study = parse_tuning(text)
    assert opts["train_cases"] + opts["valid_cases"] <= study.n_cases
    with pytest.raises(ValueError, match="tuning.stepz"):
        parse_tuning(text + "stepz = 3\n")
    with pytest.raises(ValueError, match="tuning.learning_rate"):
        parse_tuning(text.replace("learning_rate = 0.1", "learning_rate = -1.0"))
    with pytest.raises(ValueError, match="tuning.tune"):
        parse_tuning(text.replace('tune = ["gamma",', 'tune = ["lambda",'))


@pytest.fixture(scope="module")
def small_problem():
    cases = hj.stack_cases([hj.paper_case("b"), hj.paper_case("c")])
    cfg = hj.SimulationConfig(dt=2e-3, duration=1.0, log_every=1)
    weights = hj.ObjectiveWeights(settle=0.2, chattering=1e-3, estimation=1.0)
    return cases, cfg, weights


def test_forward_gradient_matches_central_differences(small_problem):
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, smoothing=1e-2,
                     segment=50, mode="forward")  # fmt: skip
    g0 = hj.TunableGains.paper()
    params, frozen = eqx.partition(g0, hj.tune_mask(filter_time_constant=True))
    val, grad = eqx.filter_jit(tuner.value_and_grad)(params, frozen, cases)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    gflat, _ = jax.flatten_util.ravel_pytree(grad)
    loss = jax.jit(lambda v: tuner.loss(eqx.combine(unravel(v), frozen), cases, smooth=True))
    assert float(loss(flat)) == pytest.approx(float(val), rel=1e-12)
    for i in (0, 3, 4, 6, 7, 11):
        errs = []
        for h in (1e-4, 1e-5, 1e-6):
            fd = (loss(flat.at[i].add(h)) - loss(flat.at[i].add(-h))) / (2 * h)
            errs.append(abs(float(fd) / float(gflat[i]) - 1.0))
        # central differences converge to the AD value at second order (until rounding)
        assert errs[-1] < 1e-4, (i, errs)
        assert errs[1] < max(errs[0] / 30, 1e-7) and errs[2] < max(errs[1] / 30, 1e-7), (i, errs)


@pytest.mark.slow
def test_reverse_mode_equals_forward_mode(small_problem):
    cases, cfg, weights = small_problem
    g0 = hj.TunableGains.paper()
    params, frozen = eqx.partition(g0, hj.tune_mask())
    out = {}
    for mode in ("forward", "reverse"):
        tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, smoothing=1e-2,
                         segment=50, mode=mode)  # fmt: skip
        out[mode] = eqx.filter_jit(tuner.value_and_grad)(params, frozen, cases)
    np.testing.assert_allclose(out["forward"][0], out["reverse"][0], rtol=1e-12)
    a, _ = jax.flatten_util.ravel_pytree(out["forward"][1])
    b, _ = jax.flatten_util.ravel_pytree(out["reverse"][1])
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)


def test_gradient_and_cma_tuning_keep_the_best_validated_gains(small_problem):
    cases, cfg, weights = small_problem
    tuner = hj.Tuner(base=hj.paper_loop(), config=cfg, weights=weights, smoothing=1e-2,
                     segment=50, mode="forward")  # fmt: skip
    paper = hj.TunableGains.paper()
    exact = eqx.filter_jit(tuner.exact_loss)
    start = float(exact(paper, cases))
    for tune, kwargs in ((hj.tune_gradient, dict(steps=2, eval_every=1)),
                         (hj.tune_cma, dict(budget=9, popsize=4))):  # fmt: skip
        best, history = tune(tuner, paper, cases, cases, **kwargs)
        valid = [r["valid"] for r in history if "valid" in r]
        assert valid[0] == pytest.approx(start, rel=1e-12)
        # the returned gains are the best validated ones, evaluated on the exact loop
        assert float(exact(best, cases)) == pytest.approx(min(valid), rel=1e-12)
        assert history[-1]["sims"] <= kwargs.get("budget", 10**9)
