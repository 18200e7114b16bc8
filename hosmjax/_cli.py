"""The `hosmjax` command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _cmd_simulate(args) -> int:
    from ._dataset import write_dataset
    from ._plots import plot_overview, save_figure
    from ._scenarios import SCENARIO_TITLES, paper_config, paper_loop, run_scenarios

    loop = paper_loop(
        discretization=args.discretization,
        derivative_source=args.derivatives,
        inner_state=args.inner_state,
    )
    config = paper_config(duration=args.duration, dt=args.dt, log_every=args.log_every)
    t0 = time.perf_counter()
    _, ds = run_scenarios(
        [(args.scenario, args.reading)], loop=loop, config=config, noise_std=args.noise
    )
    out = write_dataset(ds, args.out)
    plot_path = Path(args.plot) if args.plot else out.with_suffix("")
    fig = plot_overview(ds, 0, title=f"scenario {SCENARIO_TITLES[args.scenario]}, {args.reading}")
    paths = save_figure(fig, str(plot_path))
    status = int(ds.final_status.values[0])
    e = abs(ds.tracking_error.isel(case=0, time=-1)).max().item()
    print(f"wrote {out} and {', '.join(paths)} in {time.perf_counter() - t0:.1f} s")
    print(f"final status {status}, final max |tracking error| {e:.3e}")
    return 0


def _cmd_figures(args) -> int:
    from paper_figures import main as figures_main

    return figures_main(["--out", args.out] + (["--quick"] if args.quick else []))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hosmjax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate one of the paper's scenarios")
    s.add_argument("--scenario", choices=("a", "b", "c"), default="a")
    s.add_argument("--reading", choices=("literal", "delayed"), default="literal")
    s.add_argument("--out", required=True, help="netCDF file to write")
    s.add_argument("--plot", default=None, help="plot path stem (default: next to --out)")
    s.add_argument("--duration", type=float, default=60.0)
    s.add_argument("--dt", type=float, default=1e-3)
    s.add_argument("--log-every", type=int, default=10)
    s.add_argument("--discretization", choices=("euler", "taylor"), default="euler")
    s.add_argument(
        "--derivatives", choices=("observer", "true", "finite_difference"), default="observer"
    )
    s.add_argument("--inner-state", choices=("reconstructed", "true"), default="reconstructed")
    s.add_argument("--noise", type=float, default=0.0, help="measurement noise std [m, rad]")
    s.set_defaults(func=_cmd_simulate)

    f = sub.add_parser("figures", help="reproduce the paper's section V figures")
    f.add_argument("--out", default="paper_figures/out")
    f.add_argument("--quick", action="store_true", help="short horizon (smoke test)")
    f.set_defaults(func=_cmd_figures)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"hosmjax: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
