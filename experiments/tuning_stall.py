"""Why gradient tuning stalled at the chattering limit, measured on the default tuning study
(`sweeps/tuning.toml`, its 128 training cases, exact loop): around a stalled design, the
exact objective along the straight segment to a better design (CMA-ES's), along the
surrogate's projected descent direction with and without the chattering correction of the
line search's trial designs, and along the exact tangent of the limit (central differences of
the exact tracking and chattering terms). Prints the lines, writes JSON.

    python experiments/tuning_stall.py --design STALLED.json --reference BETTER.json \\
        --out results/tuning_stall.json

The stalled design is the gradient's without the correction: `hosmjax tune sweeps/tuning.toml
--methods gradient --out DIR` with `chattering_correction = 0` added to the file's [tuning]
table (DIR/gains_gradient.json); the reference is CMA-ES's of the same study
(`--methods cma`, with `method_seed = 101`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import hosmjax as hj

hj.split_host_devices()  # one XLA host device per core, as `hosmjax tune` has them

import equinox as eqx  # noqa: E402  (after the device count is set)
import jax  # noqa: E402
import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

ROOT = Path(__file__).resolve().parents[1]
STEPS = [0.01, 0.02, 0.04, 0.08, 0.16, 0.32]  # along unit directions, log-gain coordinates


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--design", required=True, help="gains file of the stalled design")
    p.add_argument("--reference", required=True, help="gains file of a better design")
    p.add_argument("--study", default=str(ROOT / "sweeps" / "tuning.toml"))
    p.add_argument("--fd-step", type=float, default=0.01, help="central-difference step")
    p.add_argument("--correction", type=float, default=0.998, help="share of the limit")
    p.add_argument("--out", required=True, help="output JSON file")
    a = p.parse_args(argv)
    t0 = time.perf_counter()

    problem = hj.tuning_problem(a.study)
    tuner, cases, limit = problem.tuner(), problem.train, problem.weights.chattering_limit
    stalled = hj.load_gains(a.design)
    params, frozen = eqx.partition(stalled, problem.mask)
    v0, unravel = jax.flatten_util.ravel_pytree(params)
    ref = jax.flatten_util.ravel_pytree(eqx.partition(hj.load_gains(a.reference),
                                                      problem.mask)[0])[0]  # fmt: skip
    v0, ref = np.asarray(v0), np.asarray(ref)
    d, n = v0.size, jax.tree_util.tree_leaves(cases)[0].shape[0]

    @eqx.filter_jit
    def terms(rows, cases):
        """Per design: the mean exact tracking objective, mean chattering, batch objective."""
        p_ = rows.shape[0]
        designs = jax.vmap(lambda r: eqx.combine(unravel(r), frozen))(jnp.repeat(rows, n, 0))
        tiled = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * p_), cases)
        j, tv = tuner.exact_objectives(designs, tiled)
        j, tv = j.reshape(p_, n), tv.reshape(p_, n)
        return j.mean(1), tv.mean(1), jax.vmap(tuner.batch)(j, tv)

    def evaluate(rows):
        return [np.asarray(x) for x in terms(jnp.asarray(np.atleast_2d(rows)), cases)]

    def line(direction, rows=None):
        u = direction / np.linalg.norm(direction)
        rows = v0 + np.asarray(STEPS)[:, None] * u if rows is None else rows
        j, tv, f = evaluate(rows)
        return dict(objective=(f / f0 - 1).tolist(), tracking=(j / j0 - 1).tolist(),
                    chattering_over_limit=(tv / limit).tolist())  # fmt: skip

    j0, tv0, f0 = (float(x[0]) for x in evaluate(v0))
    out = dict(study=a.study, design=a.design, reference=a.reference, steps=STEPS,
               objective=f0, tracking=j0, chattering_over_limit=tv0 / limit)  # fmt: skip

    # the straight segment to the better design
    frac = np.linspace(0.0, 1.0, 11)
    _, tv_s, f_s = evaluate(v0 + frac[:, None] * (ref - v0))
    out["segment"] = dict(fraction=frac.tolist(), objective=f_s.tolist(),
                          chattering_over_limit=(tv_s / limit).tolist(),
                          distance=float(np.linalg.norm(ref - v0)))  # fmt: skip

    # the surrogate's projected descent direction, as the tuner takes it
    key = jax.random.PRNGKey(0)  # unused by the first-order estimator
    est = eqx.filter_jit(lambda v, c: hj.estimate_gradient(tuner, v, unravel, frozen, c, key))(
        jnp.asarray(v0), cases)
    g, projected = hj.projected_direction(est["grad"], est["chattering_grad"],
                                          est["chattering"], problem.weights)  # fmt: skip
    g, normal = np.asarray(g), np.asarray(est["chattering_grad"])
    out["projected"] = bool(projected)
    out["surrogate"] = line(-g)
    trial = v0 + np.asarray(STEPS)[:, None] * (-g / np.linalg.norm(g))
    tv_t = np.asarray(out["surrogate"]["chattering_over_limit"]) * limit  # evaluated by `line`
    over = np.maximum(tv_t - a.correction * limit, 0.0)
    out["surrogate_corrected"] = line(-g, trial - (over / (normal @ normal))[:, None] * normal)

    # the exact tangent: central differences of the tracking and chattering terms
    h, eye = a.fd_step, np.eye(d)
    j_fd, tv_fd, _ = evaluate(np.concatenate([v0 + h * eye, v0 - h * eye]))
    gj, gc = (j_fd[:d] - j_fd[d:]) / (2 * h), (tv_fd[:d] - tv_fd[d:]) / (2 * h)
    nc = gc / np.linalg.norm(gc)
    tangent = gj - (gj @ nc) * nc
    seg = (ref - v0) / np.linalg.norm(ref - v0)
    cos = lambda x, y: float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))  # noqa: E731
    out["cosines"] = dict(tracking_chattering=cos(gj, gc), exact_tangent_segment=cos(-tangent, seg),
                          surrogate_exact_tangent=cos(g, tangent),
                          surrogate_chattering_exact=cos(normal, gc))  # fmt: skip
    out["exact_tangent"] = line(-tangent)
    out["seconds"] = time.perf_counter() - t0

    print(f"stalled design: objective {f0:.4e}, chattering {tv0 / limit:.4f} of the limit; "
          f"projected: {out['projected']}")  # fmt: skip
    print(f"segment to the reference ({out['segment']['distance']:.2f} away): "
          + " ".join(f"{x:.4e}" for x in f_s))  # fmt: skip
    print("cosines: " + ", ".join(f"{k} {v:+.3f}" for k, v in out["cosines"].items()))
    print("relative change of the objective [chattering / limit] at steps " + str(STEPS))
    for name in ("surrogate", "surrogate_corrected", "exact_tangent"):
        r = out[name]
        pairs = zip(r["objective"], r["chattering_over_limit"], strict=True)
        print(f"  {name:20s} " + " ".join(f"{x:+.4f} [{c:.4f}]" for x, c in pairs))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out} in {out['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
