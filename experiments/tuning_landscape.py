"""Why the smoothed surrogate and the exact loop disagreed, measured on the default tuning
study (`sweeps/tuning.toml`): the exact loop's and the surrogates' tracking and chattering
terms along the path of the former gradient tuning (Adam on the surrogate that smoothed every
level of the observer, the sign included) and along random directions from the paper's
gains, as a function of the smoothing width; and the alignment of each surrogate's gradient
with central differences of the exact objective. Prints tables, writes JSON and a figure.

    python experiments/tuning_landscape.py --out results/tuning_landscape

Surrogates: "absolute" widths eps (every power and the sign smoothed at eps, and |dF| in the
total variation: the former surrogate, eps = 1e-2 its default) and "relative" widths
c L dt^k (the fractional powers only, the sign exact: the current one, c = 100 its default).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

ROOT = Path(__file__).resolve().parents[1]
SURROGATES = [("exact", 0.0, "relative"), ("absolute 1e-3", 1e-3, "absolute"),
              ("absolute 1e-2", 1e-2, "absolute"), ("absolute 1e-1", 1e-1, "absolute"),
              ("relative 30", 30.0, "relative"), ("relative 100", 100.0, "relative"),
              ("relative 1000", 1000.0, "relative")]  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--study", default=str(ROOT / "sweeps" / "tuning.toml"))
    p.add_argument("--cases", type=int, default=32, help="training cases (both readings)")
    p.add_argument("--directions", type=int, default=3)
    p.add_argument("--path-steps", type=int, default=20, help="steps of the former tuning")
    p.add_argument("--fd-step", type=float, default=0.03, help="central-difference step")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    opts, study = hj.parse_tuning(Path(a.study).read_text())
    base, cases, config = hj.study_batch(study, hj.split_indices(study, a.cases))
    paper = hj.TunableGains.paper()
    mask = hj.tune_mask()
    params, frozen = eqx.partition(paper, mask)
    flat0, unravel = jax.flatten_util.ravel_pytree(params)
    d = flat0.size
    settle, seg = opts["settle"], 100
    options = hj.backend_compiler_options()

    def gains(v):
        return eqx.combine(unravel(v), frozen)

    def terms(v, cs, c, mode):
        loop = gains(v).apply(base, c, mode)
        m = hj.batch_metrics(loop, cs, config, settle, seg, False)
        return jnp.stack([jnp.mean(m.mse_tracking), jnp.mean(m.chattering),
                          jnp.mean(m.lost_fraction)])  # fmt: skip

    @eqx.filter_jit(compiler_options=options)
    def population(rows, cs, c, mode):
        """(tracking, chattering, lost) of every row's design on every case."""
        n = jax.tree_util.tree_leaves(cs)[0].shape[0]
        p_ = rows.shape[0]
        designs = jax.vmap(lambda v: gains(v).apply(base, c, mode))(jnp.repeat(rows, n, axis=0))
        tiled = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * p_), cs)
        m = hj.batch_metrics(designs, tiled, config, settle, seg, False, batch_loop=True)
        return jnp.stack([m.mse_tracking.reshape(p_, n).mean(1),
                          m.chattering.reshape(p_, n).mean(1),
                          m.lost_fraction.reshape(p_, n).mean(1)], axis=1)  # fmt: skip

    paper_tv = float(population(flat0[None], cases, 0.0, "relative")[0, 1])
    limit = opts["chattering_ratio"] * paper_tv

    def objective(t):  # the tuning objective from (tracking, chattering, lost)
        return (t[..., 0] + opts["w_failure"] * t[..., 2]
                + opts["chattering_penalty"] * np.maximum(t[..., 1] / limit - 1, 0) ** 2)

    results = dict(cases=a.cases, paper_chattering=paper_tv, limit=limit, surrogates={})

    # 1. The former gradient tuning's path: Adam (clip, cosine schedule) on the surrogate
    #    that smoothed every level at eps = 1e-2, the objective with the chattering constraint.
    @eqx.filter_jit(compiler_options=options)
    def old_value_and_grad(v, cs):
        def f(v_):
            t = terms(v_, cs, 1e-2, "absolute")
            return t[0] + opts["w_failure"] * t[2] + jnp.maximum(t[1] / limit - 1, 0) ** 2

        return jax.value_and_grad(f)(v)

    sched = optax.cosine_decay_schedule(0.1, a.path_steps, alpha=0.1)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(sched))
    v = flat0
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(v)
    path = [np.asarray(v)]
    for _ in range(a.path_steps):
        _, g = old_value_and_grad(v, cases)
        with jax.numpy_dtype_promotion("standard"):
            upd, state = opt.update(g, state, v)
        v = v + upd
        path.append(np.asarray(v))
    path = np.stack(path)
    print(f"former gradient path: {a.path_steps} steps ({time.perf_counter() - t_start:.0f} s)",
          flush=True)  # fmt: skip

    # 2. Tracking and chattering of every surrogate along the path and along random directions
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(a.directions, d))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ts = np.linspace(-0.6, 0.6, 13)
    for name, c, mode in SURROGATES:
        on_path = np.asarray(population(jnp.asarray(path), cases, c, mode))
        lines = [np.asarray(population(jnp.asarray(flat0[None] + ts[:, None] * dv[None]), cases,
                                       c, mode)) for dv in dirs]  # fmt: skip
        results["surrogates"][name] = dict(width=c, mode=mode, path=on_path.tolist(),
                                           directions=[x.tolist() for x in lines])  # fmt: skip
        print(f"  {name:14s} at the paper's gains: tracking {on_path[0, 0]:.3e} m^2, chattering "
              f"{on_path[0, 1]:7.1f} N/s", flush=True)  # fmt: skip
    results["path_steps"] = a.path_steps
    results["ts"] = ts.tolist()

    # 3. Gradient alignment: each surrogate's pathwise gradient (tracking, chattering) against
    #    central differences of the exact loop at the paper's gains
    h = a.fd_step
    rows = np.concatenate([flat0[None] + h * np.eye(d), flat0[None] - h * np.eye(d)])
    fd_vals = np.asarray(population(jnp.asarray(rows), cases, 0.0, "relative"))
    fd = (fd_vals[:d, :2] - fd_vals[d:, :2]).T / (2 * h)  # (2, d)
    results["fd"] = dict(step=h, gradient=fd.tolist())

    def cos(x, y):
        return float(np.dot(x, y) / (np.linalg.norm(x) * np.linalg.norm(y)))

    print(f"gradient alignment with central differences of the exact loop (h = {h:g}):",
          flush=True)  # fmt: skip
    align = {}
    for name, c, mode in SURROGATES[1:]:
        jac = eqx.filter_jit(jax.jacfwd(lambda v_, cs, c=c, mode=mode: terms(v_, cs, c, mode)[:2]),
                             compiler_options=options)(flat0, cases)  # fmt: skip
        jac = np.asarray(jac)
        finite = bool(np.all(np.isfinite(jac)))
        align[name] = dict(
            cos_tracking=cos(jac[0], fd[0]) if finite else None,
            cos_chattering=cos(jac[1], fd[1]) if finite else None,
            norm_ratio_tracking=float(np.linalg.norm(jac[0]) / np.linalg.norm(fd[0])),
            norm_ratio_chattering=float(np.linalg.norm(jac[1]) / np.linalg.norm(fd[1])),
        )  # fmt: skip
        r = align[name]
        print(f"  {name:14s} cos tracking {r['cos_tracking'] or float('nan'):+.3f}, chattering "
              f"{r['cos_chattering'] or float('nan'):+.3f}; |grad| / |fd| tracking "
              f"{r['norm_ratio_tracking']:.2g}, chattering {r['norm_ratio_chattering']:.2g}",
              flush=True)  # fmt: skip
    # the exact loop's ZO estimate (per-case antithetic, as in tuning) and the blend
    tuner = hj.Tuner(base=base, config=config, weights=hj.ObjectiveWeights(
        settle=settle, chattering=1e-6), segment=seg)  # fmt: skip
    n = a.cases
    zo_fn = jax.jit(lambda v_, k: hj.zeroth_order_samples(
        tuner, v_, unravel, frozen, cases, k, opts["zeroth_order_sigma"]))  # fmt: skip
    z = zo_fn(flat0, jax.random.PRNGKey(0))
    zo = np.asarray((z["u"][:, None] * z["delta"]).mean(0))
    fd_obj = fd[0] + 1e-6 * fd[1]
    align["zeroth order (per-case, sigma 0.05)"] = dict(cos_objective=cos(zo, fd_obj), n=n)
    print(f"  ZO per case (N = {n}): cos with the exact objective's central differences "
          f"{cos(zo, fd_obj):+.3f}", flush=True)  # fmt: skip
    results["alignment"] = align
    results["wall_s"] = time.perf_counter() - t_start
    (out / "landscape.json").write_text(json.dumps(results, indent=1))
    plot(results, objective, out / "landscape")
    print(f"wrote {out} ({results['wall_s']:.0f} s)")
    return 0


def plot(results, objective, stem):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt_

    s = results["surrogates"]
    steps = np.arange(results["path_steps"] + 1)
    ts = np.asarray(results["ts"])
    fig, axes = plt_.subplots(2, 3, figsize=(14, 7.5), constrained_layout=True)
    styles = {"exact": dict(color="k", lw=2.2)}
    palette = plt_.cm.viridis(np.linspace(0.0, 0.85, len(s) - 1))
    for (name, _), col in zip(list(s.items())[1:], palette, strict=True):
        styles[name] = dict(color=col, lw=1.2, ls="--" if "absolute" in name else "-")
    for name, r in s.items():
        pth = np.asarray(r["path"])
        axes[0, 0].plot(steps, objective(pth), label=name, **styles[name])
        axes[0, 1].plot(steps, pth[:, 0], **styles[name])
        axes[0, 2].plot(steps, pth[:, 1], **styles[name])
        line = np.asarray(r["directions"][0])
        axes[1, 0].plot(ts, line[:, 0], **styles[name])
        axes[1, 1].plot(ts, line[:, 1], **styles[name])
    axes[0, 2].axhline(results["limit"], color="r", lw=0.8, ls=":", label="chattering limit")
    axes[1, 1].axhline(results["limit"], color="r", lw=0.8, ls=":")
    axes[0, 0].set_title("tuning objective along the former gradient path")
    axes[0, 1].set_title("tracking term along that path")
    axes[0, 2].set_title("chattering term along that path")
    axes[1, 0].set_title("tracking term along a random direction")
    axes[1, 1].set_title("chattering term along a random direction")
    for ax in axes[0]:
        ax.set_xlabel("Adam step on the absolute 1e-2 surrogate")
    for ax in axes[1, :2]:
        ax.set_xlabel("step along the direction (log gains)")
    axes[0, 0].set_ylabel("objective")
    axes[0, 1].set_ylabel("mean squared tracking error [m$^2$]")
    axes[0, 2].set_ylabel("rotor-force TV [N/s]")
    axes[1, 0].set_ylabel("mean squared tracking error [m$^2$]")
    axes[1, 1].set_ylabel("rotor-force TV [N/s]")
    for ax in (axes[0, 0], axes[0, 1], axes[1, 0]):
        ax.set_yscale("log")
    al = results["alignment"]
    names = [n for n in al if "cos_tracking" in al[n]]
    x = np.arange(len(names))
    ct = [al[n]["cos_tracking"] if al[n]["cos_tracking"] is not None else np.nan for n in names]
    cc = [al[n]["cos_chattering"] if al[n]["cos_chattering"] is not None else np.nan
          for n in names]  # fmt: skip
    axes[1, 2].bar(x - 0.2, ct, 0.4, label="tracking")
    axes[1, 2].bar(x + 0.2, cc, 0.4, label="chattering")
    axes[1, 2].set_xticks(x, names, rotation=35, ha="right", fontsize=8)
    axes[1, 2].set_ylim(-1, 1)
    axes[1, 2].axhline(0, color="k", lw=0.5)
    axes[1, 2].set_title("cosine of the surrogate's gradient with\n"
                         "central differences of the exact loop")  # fmt: skip
    axes[1, 2].legend(fontsize=8)
    axes[0, 0].legend(fontsize=7)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"surrogates against the exact loop ({results['cases']} training cases of "
                 "sweeps/tuning.toml)")  # fmt: skip
    hj.save_figure(fig, str(stem))


if __name__ == "__main__":
    raise SystemExit(main())
