"""The `hosmjax` command line.

It reaches the library through the package's public namespace, whose names are imported on
first use (`hosmjax/__init__.py`): `hosmjax --help` and a refused option load no JAX, and a
command loads what it uses. JAX's float64 mode is switched on before JAX is loaded
(`_enable_x64`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import hosmjax as hj


def _check_output_file(path: Path, option: str, suffix: str, force: bool) -> None:
    """Refuse, before any work, an output file that cannot or must not be written: the wrong
    suffix, a directory, a missing or read-only parent, an existing file without --force."""
    if path.suffix != suffix:
        raise ValueError(f"{option} must name a {suffix} file; got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"{option} {str(path)!r} is a directory; give a {suffix} file name")
    hj.check_output_dir(path.parent, option)  # created if missing, in a writable directory
    if path.exists() and not force:
        raise ValueError(f"{option} {str(path)!r} exists; pass --force to overwrite it")


MEMORY_SHARE = 0.25
"""Outputs estimated above this share of the machine's memory need --yes."""
TIME_LIMIT_S = 3600.0
"""Monte Carlo studies estimated to take longer than this need --yes."""


def _memory_bytes() -> int:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def _check_memory(need: float, what: str, advice: str, yes: bool) -> None:
    """Refuse, unless `yes`, work whose outputs are estimated at `need` bytes, more than
    `MEMORY_SHARE` of this machine's memory."""
    have = _memory_bytes()
    if need > MEMORY_SHARE * have and not yes:
        raise ValueError(
            f"{what} needs about {_gib(need)} of memory, more than {MEMORY_SHARE:.0%} of "
            f"this machine's {_gib(have)}; {advice}, or pass --yes to run it anyway"
        )


def _cmd_simulate(args) -> int:
    # the options by the names the user typed (the library would name its own fields)
    if not args.duration > 0:
        raise ValueError(f"--duration must be > 0 s; got {args.duration}")
    if not 0 < args.dt <= args.duration:
        raise ValueError(f"--dt must lie in (0, --duration]; got {args.dt}")
    if args.log_every < 1:
        raise ValueError(f"--log-every must be >= 1; got {args.log_every}")
    if args.noise is not None and not args.noise >= 0:
        raise ValueError(f"--noise must be >= 0 (m, rad); got {args.noise}")
    out = Path(args.out)
    _check_output_file(out, "--out", ".nc", args.force)
    plot_stem = Path(args.plot) if args.plot else out.with_suffix("")
    if plot_stem.suffix in (".png", ".pdf"):
        plot_stem = plot_stem.with_suffix("")
    for ext in (".png", ".pdf"):
        _check_output_file(plot_stem.with_suffix(ext), "--plot", ext, args.force)
    loop = hj.paper_loop(
        discretization=args.discretization,
        derivative_source=args.derivatives,
        inner_state=args.inner_state,
    )
    if args.gains:
        loop = hj.load_gains(args.gains).apply(loop)
    config = hj.paper_config(duration=args.duration, dt=args.dt, log_every=args.log_every)
    # the logged trajectory, held about three times (result, dataset, file encoding)
    case = hj.paper_case(args.scenario, reading=args.reading)
    need = 3 * hj.trajectory_nbytes(loop, case, config)
    _check_memory(need, f"logging {config.n_logs} samples (--duration {args.duration:g} s, "
                  f"--dt {args.dt:g} s, --log-every {args.log_every})",
                  "raise --log-every or shorten --duration", args.yes)  # fmt: skip
    t0 = time.perf_counter()
    _, ds = hj.run_scenarios(
        [(args.scenario, args.reading)], loop=loop, config=config, noise_std=args.noise
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out = hj.write_dataset(ds, out)
    title = f"scenario {hj.SCENARIO_TITLES[args.scenario]}, {args.reading}"
    paths = hj.save_figure(hj.plot_overview(ds, 0, title=title), str(plot_stem))
    status = int(ds.final_status.values[0])
    e = abs(ds.tracking_error.isel(case=0, time=-1)).max().item()
    print(f"wrote {out} and {', '.join(paths)} in {time.perf_counter() - t0:.1f} s")
    print(f"final status {status}, final max |tracking error| {e:.3e}")
    return 0


def _cmd_figures(args) -> int:
    """Run the figure script `paper_figures` of the repository (it lives beside the package,
    in a checkout) in a fresh process, as `make figures` does."""
    root = _checkout_with("paper_figures/__main__.py", "figures")
    # the paths as the user gave them, from the user's directory
    argv = ["--out", str(Path(args.out).resolve())] + (["--quick"] if args.quick else [])
    argv += ["--force"] if args.force else []
    argv += ["--gains", str(Path(args.gains).resolve())] if args.gains else []
    argv += ["--no-compile-cache"] if args.no_compile_cache else []
    cmd = [sys.executable, "-m", "paper_figures", *argv]
    return subprocess.run(cmd, cwd=root, check=False).returncode


def _checkout_with(relative: str, command: str) -> Path:
    """The repository checkout (the working directory, or the one this package is in) that
    holds `relative`; ValueError if there is none."""
    for root in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (root / relative).is_file():
            return root
    raise ValueError(f"{command}: {relative} not found; run from a checkout of the hosmjax "
                     "repository")  # fmt: skip


def parse_cluster(spec: str) -> int:
    """The number of workers of a ``local:N`` cluster spec (``--cluster``)."""
    kind, _, n = spec.partition(":")
    if kind != "local" or not n.isdigit() or int(n) < 1:
        raise ValueError(f"--cluster must be local:N with N >= 1 worker processes; got {spec!r}")
    return int(n)


def _cluster_arg(spec: str) -> int:
    try:
        return parse_cluster(spec)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--cluster ")) from None


def _cmd_montecarlo(args) -> int:
    if args.chunk_size < 1:
        raise ValueError(f"--chunk-size must be >= 1 (cases per compiled batch); got "
                         f"{args.chunk_size}")  # fmt: skip
    n_local = hj.local_device_count()
    if args.devices is not None and not 1 <= args.devices <= n_local:
        raise ValueError(
            f"--devices must lie in [1, {n_local}] (the devices JAX sees here); got "
            f"{args.devices}. On a CPU, start with "
            "XLA_FLAGS=--xla_force_host_platform_device_count=K for K host devices"
        )
    study = hj.load_study(args.study)
    size = hj.study_size(study, args.chunk_size)
    # the merge holds the chunks and the merged results
    _check_memory(3 * (size["results_bytes"] + size["traces_bytes"]),
                  f"the study ({size['cases']} cases)", "lower study.cases or the grid",
                  args.yes)  # fmt: skip
    print(f"{size['cases']} cases in {size['chunks']} chunks, {size['case_steps']:.3g} "
          f"case-steps; results about {size['results_bytes'] / 2**20:.3g} MiB")  # fmt: skip
    t0 = time.perf_counter()
    if args.scheduler is not None or args.cluster is not None:
        if args.devices is not None:
            raise ValueError("--devices is a worker's own on a cluster (its XLA_FLAGS)")
        with hj.cluster_client(args.scheduler, args.cluster) as client:
            hj.run_study_dask(study, args.out, client, chunk_size=args.chunk_size,
                              resume=args.resume, force=args.force,
                              progress=not args.no_progress, gains=args.gains)  # fmt: skip
    else:
        hj.run_study(
            study,
            args.out,
            chunk_size=args.chunk_size,
            resume=args.resume,
            force=args.force,
            n_devices=args.devices,
            progress=not args.no_progress,
            gains=args.gains,
            time_limit_s=None if args.yes else TIME_LIMIT_S,
        )
    print(f"{study.n_cases} cases in {args.out} ({time.perf_counter() - t0:.1f} s)")
    table, paths = hj.report(args.out, plots=not args.no_plots)
    print(table)
    if paths:
        print("figures: " + ", ".join(p for p in paths if p.endswith(".png")))
    return 0


def _cmd_compare(args) -> int:
    if args.chunk_size < 1:
        raise ValueError(f"--chunk-size must be >= 1 (cases per compiled batch); got "
                         f"{args.chunk_size}")  # fmt: skip
    designs = hj.load_compare(args.study)
    sizes = [hj.study_size(s, args.chunk_size) for s in designs.values()]
    _check_memory(3 * sum(z["results_bytes"] + z["traces_bytes"] for z in sizes),
                  f"the comparison ({len(designs)} designs)", "lower study.cases or the grid",
                  args.yes)  # fmt: skip
    print(f"{len(designs)} designs ({', '.join(designs)}) x {sizes[0]['cases']} cases, "
          f"{sum(z['case_steps'] for z in sizes):.3g} case-steps")  # fmt: skip
    t0 = time.perf_counter()
    datasets = hj.run_compare(designs, args.out, chunk_size=args.chunk_size, resume=args.resume,
                           force=args.force, progress=not args.no_progress)  # fmt: skip
    print(f"compared in {args.out} ({time.perf_counter() - t0:.1f} s)")
    table, paths = hj.compare_report(args.out, datasets, plots=not args.no_plots)
    print(table)
    print("written: " + ", ".join(p for p in paths if not p.endswith(".pdf")))
    return 0


def _cmd_report(args) -> int:
    table, paths = hj.report(
        args.dir, plots=not args.no_plots, failure_map=tuple(args.map) if args.map else None
    )
    print(table)
    if paths:
        print("figures: " + ", ".join(p for p in paths if p.endswith(".png")))
    return 0


def _cmd_tune(args) -> int:
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1 (gradient iterations); got {args.steps}")
    if args.budget is not None and not args.budget > 0:
        raise ValueError(f"--budget must be > 0 seconds per method; got {args.budget}")
    overrides = dict(steps=args.steps, budget_s=args.budget, methods=args.methods,
                     resume=args.resume, force=args.force)  # fmt: skip
    t0 = time.perf_counter()
    if args.front:
        hj.run_front(args.study, args.out, ratios=args.ratios, **overrides)
        print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s (front.png, one directory "
              "per chattering budget)")  # fmt: skip
        return 0
    summary = hj.run_tuning(args.study, args.out, **overrides)
    walls = ", ".join(f"{m} {w:.0f} s" for m, w in summary["wall_s"].items())
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s ({walls}; "
          f"{summary['n_tuned']} tuned gains)")  # fmt: skip
    for r in summary["held_out"]:
        if not r["meets_chattering_limit"]:
            print(f"note: {r['design']} exceeds the chattering limit on the held-out cases "
                  f"({r['chattering_ratio']:.3f} x the paper's)")  # fmt: skip
    return 0


def _cmd_bench(args) -> int:
    """Run the benchmark suite `experiments/benchmarks/suite.py` of the repository in a fresh
    process, with the host split into one XLA device per core and (by the suite) XLA's
    multi-output fusion on unless ``--no-fusion``; both are set before JAX starts."""
    relative = "experiments/benchmarks/suite.py"
    suite = _checkout_with(relative, "bench") / relative
    if Path(args.out).exists() and not args.force:
        raise ValueError(f"--out {args.out!r} exists; pass --force to overwrite it")
    env = dict(os.environ)
    hj.split_host_devices(env, args.devices)
    cmd = [sys.executable, str(suite), "--out", args.out]
    for flag in ("sizes", "sections", "duration", "repeats", "tuning_modes"):
        value = getattr(args, flag)
        if value is not None:
            values = value if isinstance(value, list) else [value]
            cmd += ["--" + flag.replace("_", "-"), *map(str, values)]
    if args.quick:
        cmd.append("--quick")
    if args.no_fusion:  # the suite turns XLA's multi-output fusion on otherwise
        _check_fusion_off(env)
        cmd.append("--no-fusion")
    return subprocess.run(cmd, env=env, check=False).returncode


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help texts end with their default, unless they state it or there is none."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default in (None, False, argparse.SUPPRESS) or "default" in text
                or not action.option_strings):  # fmt: skip
            return text
        return f"{text} (default: %(default)s)".strip()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hosmjax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate one of the paper's scenarios")
    s.add_argument("--scenario", choices=("a", "b", "c"), default="a",
                   help="section V scenario: none, force or moment disturbances")  # fmt: skip
    s.add_argument("--reading", choices=("literal", "delayed"), default="literal",
                   help='reading of "switched on" (docs/model.md)')  # fmt: skip
    s.add_argument("--out", required=True, help="netCDF file to write (.nc)")
    s.add_argument("--plot", default=None,
                   help="plot path stem, written as .png and .pdf (default: --out without .nc)")
    s.add_argument("--force", action="store_true", help="overwrite existing output files")
    s.add_argument("--duration", type=float, default=60.0, help="simulated time [s]")
    s.add_argument("--dt", type=float, default=1e-3, help="control period [s]")
    s.add_argument("--log-every", type=int, default=10, help="log every this many steps")
    s.add_argument("--discretization", choices=("euler", "taylor"), default="euler",
                   help="observer discretization")  # fmt: skip
    s.add_argument("--derivatives", choices=("observer", "true", "finite_difference",
                                             "high_gain", "extended_state"),
                   default="observer", help="source of the output derivatives")  # fmt: skip
    s.add_argument("--inner-state", choices=("reconstructed", "true"), default="reconstructed",
                   help="state used by the inner loop")  # fmt: skip
    s.add_argument(
        "--noise", type=float, default=None, help="measurement noise std [m, rad] (default none)"
    )
    s.add_argument("--gains", default=None, help="gains JSON written by `hosmjax tune`")
    s.add_argument("--yes", action="store_true",
                   help="run even when the log would need over a quarter of the memory")
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser(
        "tune", help="tune the observer and controller gains (gradients, CMA-ES, random search, "
        "gradients then CMA-ES)"
    )
    t.add_argument("study", help="tuning TOML (a Monte Carlo study plus a [tuning] table), "
                   "e.g. sweeps/tuning.toml")  # fmt: skip
    t.add_argument("--out", required=True, help="output directory")
    t.add_argument("--budget", type=float, default=None,
                   help="wall-time budget per method [s] (default: tuning.budget_s)")  # fmt: skip
    t.add_argument("--steps", type=int, default=None,
                   help="at most this many gradient iterations")  # fmt: skip
    t.add_argument("--methods", nargs="+", default=None,
                   choices=("gradient", "cma", "random", "hybrid"),
                   help="methods to run (default: tuning.methods)")  # fmt: skip
    t.add_argument("--front", action="store_true",
                   help="trade-off front: tune at each budget of tuning.front_ratios")  # fmt: skip
    t.add_argument("--ratios", type=float, nargs="+", default=None,
                   help="chattering budgets of --front (times the paper's)")  # fmt: skip
    t.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out from its checkpoints")
    t.add_argument("--force", action="store_true", help="discard a tuning run in --out")
    _compile_cache_option(t)
    _fusion_option(t)
    t.set_defaults(func=_cmd_tune)

    f = sub.add_parser("figures", help="reproduce the paper's section V figures")
    f.add_argument("--out", default="paper_figures/out")
    f.add_argument("--quick", action="store_true", help="short horizon (smoke test)")
    f.add_argument("--gains", default=None, help="gains JSON written by `hosmjax tune`")
    f.add_argument("--force", action="store_true",
                   help="overwrite the figures and datasets of an earlier run in --out")
    _compile_cache_option(f)
    f.set_defaults(func=_cmd_figures)

    mc = sub.add_parser("montecarlo", help="run (or resume) a Monte Carlo study from a TOML file")
    mc.add_argument("study", help="study configuration (TOML), e.g. sweeps/turbulence.toml")
    mc.add_argument("--out", required=True, help="output directory")
    mc.add_argument("--resume", action="store_true", help="continue an interrupted study")
    mc.add_argument("--force", action="store_true", help="discard an existing study in --out")
    mc.add_argument("--chunk-size", type=int, default=256, help="cases per compiled batch")
    mc.add_argument("--devices", type=int, default=None, help="local devices (default all)")
    mc.add_argument("--no-progress", action="store_true", help="no progress bar")
    mc.add_argument("--no-plots", action="store_true", help="print the table only")
    mc.add_argument("--yes", action="store_true",
                    help="run a study estimated at over an hour (calibrated on its first "
                    "chunks) or over a quarter of the memory")  # fmt: skip
    mc.add_argument(
        "--gains",
        default=None,
        help="gains JSON written by `hosmjax tune` (replaces the study's observer and "
        "controller gains; a resumed study needs the same file)",
    )
    where = mc.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run the chunks as tasks of the Dask scheduler at ADDRESS "
                       "(tcp://HOST:PORT; needs hosmjax[cluster] and a shared --out)")  # fmt: skip
    where.add_argument("--cluster", default=None, metavar="local:N", type=_cluster_arg,
                       help="run the chunks on a Dask LocalCluster of N worker processes")
    _compile_cache_option(mc)
    _fusion_option(mc)
    mc.set_defaults(func=_cmd_montecarlo)

    c = sub.add_parser("compare", help="run the same sampled cases through several designs")
    c.add_argument("study", help="comparison TOML (a study plus a [compare] table), e.g. "
                   "sweeps/compare_observers.toml")  # fmt: skip
    c.add_argument("--out", required=True, help="output directory (one study per design)")
    c.add_argument("--resume", action="store_true", help="continue an interrupted comparison")
    c.add_argument("--force", action="store_true", help="discard an existing comparison")
    c.add_argument("--chunk-size", type=int, default=256, help="cases per compiled batch")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.add_argument("--no-plots", action="store_true", help="write the table only")
    c.add_argument("--yes", action="store_true",
                   help="run a comparison over a quarter of the memory")  # fmt: skip
    _compile_cache_option(c)
    _fusion_option(c)
    c.set_defaults(func=_cmd_compare)

    b = sub.add_parser("bench", help="benchmark suite: throughput, stages, NumPy yardstick")
    b.add_argument("--out", default="experiments/benchmarks/results/suite.json")
    b.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    b.add_argument("--force", action="store_true", help="overwrite an existing --out")
    b.add_argument("--devices", type=int, default=None, help="host devices (default: cores)")
    b.add_argument("--sizes", type=int, nargs="+", default=None, help="batch sizes N")
    b.add_argument(
        "--sections", nargs="+", default=None,
        choices=("loop", "montecarlo", "stages", "lie", "tuning", "numpy"), help="default: all",
    )  # fmt: skip
    b.add_argument("--duration", type=float, default=None, help="simulated seconds per run")
    b.add_argument("--repeats", type=int, default=None)
    b.add_argument("--tuning-modes", nargs="+", default=None, choices=("forward", "reverse"))
    _fusion_option(b)
    b.set_defaults(func=_cmd_bench)

    r = sub.add_parser("report", help="summarise a Monte Carlo study directory")
    r.add_argument("dir", help="output directory of `hosmjax montecarlo`")
    r.add_argument("--map", nargs=2, metavar=("X", "Y"),
                   help="inputs of the failure map (NAME, or NAME[i] for component i of a "
                   "vector input)")  # fmt: skip
    r.add_argument("--no-plots", action="store_true", help="print the table only")
    r.set_defaults(func=_cmd_report)
    for command in sub.choices.values():  # every help text shows its default
        command.formatter_class = _DefaultsFormatter
    return p


def _compile_cache_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="compile every program afresh (by default a command-line run "
                        "keeps them in OUT/jax_cache, so that a resumed or repeated "
                        "run of the same shapes loads them; JAX_COMPILATION_CACHE_DIR, where "
                        "set, is used instead)")  # fmt: skip


def _check_fusion_off(env) -> None:
    """`--no-fusion` cannot take back the fusion that `XLA_FLAGS` turns on: refuse it."""
    if hj.multi_output_fusion(env):
        raise ValueError(
            f"--no-fusion: XLA_FLAGS turns XLA's multi-output fusion on ({hj.MULTI_OUTPUT_FUSION} "
            "in --xla_backend_extra_options); remove it there to run without it"
        )


def _fusion_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-fusion", action="store_true",
                        help="leave XLA's multi-output fusion off (by default a command-line "
                        "run adds it to XLA_FLAGS: the same results to rounding, faster; the "
                        "README's performance section)")  # fmt: skip


def _enable_x64() -> None:
    """Switch on JAX's float64 mode (hosmjax computes in float64): through JAX's config where
    JAX is loaded already (`main` called from Python), else by ``JAX_ENABLE_X64``, which JAX
    reads when it is loaded, on the first use of a library name."""
    jax = sys.modules.get("jax")
    if jax is not None:
        jax.config.update("jax_enable_x64", True)
    else:
        os.environ["JAX_ENABLE_X64"] = "1"


_RESUME_HINTS = {
    "montecarlo": "every finished chunk is kept; continue with the same command and --resume",
    "compare": "every finished chunk is kept; continue with the same command and --resume",
    "tune": "every method's last iteration is kept in --out; continue with the same command "
    "and --resume",
    "simulate": "nothing was written",
}


def main(argv: list[str] | None = None) -> int:
    """Run one command. Expected failures (bad input, bad paths, OS errors) print one line
    naming the file or option and exit with 2; Ctrl-C exits with 130 and says how to go on;
    anything else is a bug and shows its traceback."""
    args = build_parser().parse_args(argv)
    name = f"hosmjax {args.command}"
    writes_dir = args.command in ("montecarlo", "compare", "tune")  # an --out directory
    process = argv is None and writes_dir
    try:
        if process:
            # a command-line process, before JAX's backend starts: the Monte Carlo chunks
            # and the tuning batches are laid out over every core (`run_study`,
            # `shard_cases`), and XLA fuses a value several loops consume into one loop
            # (`use_multi_output_fusion`)
            hj.split_host_devices()
            if args.no_fusion:
                _check_fusion_off(os.environ)
            else:
                hj.use_multi_output_fusion()
        _enable_x64()
        if writes_dir:  # before any work
            hj.check_output_dir(args.out)
        if process and not args.no_compile_cache:  # a resumed or repeated run loads its
            hj.use_compilation_cache(Path(args.out) / hj.COMPILE_CACHE)  # programs
        return args.func(args)
    except ValueError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{name}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional extra that is not installed (hosmjax[cluster])
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = _RESUME_HINTS.get(args.command, "")
        print(f"\n{name}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
