"""Reproduce every figure of the paper's section V in batch, and check its claims in numbers.

``python -m paper_figures --out DIR [--quick] [--redraw] [--gains FILE]`` writes to DIR:

- ``figNN.png``, ``figNN.pdf`` (NN = 03..13) and ``figNN.nc``, the dataset each figure is
  drawn from (``--redraw`` redraws every figure from these without simulating);
- ``data/<batch>.nc``: the simulated batches (see `paper_figures._simulate`);
- ``claims.md``: the paper's claims, each with the number that tests it and a verdict,
  computed from ``data/`` by `paper_figures._claims.compute_claims` (also printed).

``--readme-copies`` (what ``make figures`` passes) also refreshes the repository's copies,
``paper_figures/figures/figNN.png`` and ``paper_figures/FIGURES.md``; without it nothing is
written outside DIR. It is refused with ``--quick`` and with ``--gains``: the README shows
the paper's gains at full length.

``--gains FILE`` (a gains file written by ``hosmjax tune``) runs every loop with those tuned
observer and controller gains instead of the paper's: the datasets record them (attributes
``gains``, ``gains_source``), each figure is labelled with them, and ``claims.md`` (and
``FIGURES.md``) say so under the title. ``--redraw`` takes the gains from the datasets.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

__all__ = ["main"]

FIGURES = ("fig03", "fig04", "fig05", "fig06", "fig07", "fig08", "fig09", "fig10", "fig11",
           "fig12", "fig13")  # fmt: skip
README_DIR = Path(__file__).resolve().parent / "figures"
README_DPI = 120


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m paper_figures", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="paper_figures/out", help="output folder")
    p.add_argument("--quick", action="store_true", help="3 s horizon, every step logged (CI)")
    p.add_argument("--redraw", action="store_true",
                   help="redraw the figures and the claims from the datasets in --out")  # fmt: skip
    p.add_argument("--readme-copies", action="store_true",
                   help="also refresh paper_figures/figures/ and FIGURES.md (make figures)")
    p.add_argument("--gains", default=None,
                   help="gains JSON written by `hosmjax tune` (default: the paper's gains)")
    p.add_argument("--force", action="store_true",
                   help="overwrite the figures and datasets of an earlier run in --out")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile every program afresh (by default the script keeps them in "
                   "OUT/jax_cache, so that the next run loads them)")  # fmt: skip
    return p


def _label_gains(fig, gains) -> None:
    """Mark a figure drawn with tuned gains (bottom left corner: the gains file's name)."""
    if gains is not None:
        name = Path(gains.get("source") or "?").name
        fig.text(0.003, 0.003, f"tuned gains: {name}", ha="left", va="bottom", fontsize=5,
                 color="0.35")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.redraw and args.gains:
        parser.error("--redraw takes the gains from the saved datasets; drop --gains")
    if args.readme_copies and (args.quick or args.gains):
        parser.error("--readme-copies refreshes the README's figures of the paper's gains at "
                     "full length; drop --quick and --gains, or drop --readme-copies")  # fmt: skip
    import jax

    jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64
    t_start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    import hosmjax as hj

    from ._claims import claims_markdown, compute_claims
    from ._draw import DRAW, figure_dataset
    from ._simulate import BATCH_VARIABLES, BATCHES, FULL, QUICK, batch_gains, simulate_all

    try:  # before any work: the output directory and the gains file
        out = hj.check_output_dir(args.out)
        if args.gains:
            hj.load_gains(args.gains)
    except ValueError as exc:
        parser.error(str(exc))
    data = out / "data"
    earlier = [p.name for p in (out / "claims.md", data) if p.exists()]
    if earlier and not (args.force or args.redraw):
        parser.error(f"{out} holds an earlier run ({', '.join(earlier)}); pass --force to "
                     "overwrite it, --redraw to redraw it, or another --out")  # fmt: skip
    if argv is None and not args.no_compile_cache:  # a script's process (`make figures`)
        hj.use_compilation_cache(out / hj.COMPILE_CACHE)
    if args.redraw:
        log(f"reading the saved datasets from {out}")
        missing = [str(data / f"{b}.nc") for b in BATCHES if not (data / f"{b}.nc").is_file()]
        if missing:
            parser.error(
                f"--redraw needs the datasets of every batch; missing: {', '.join(missing)} "
                "(written by an older version, or never): simulate again without --redraw"
            )
        batches = {b: hj.read_dataset(data / f"{b}.nc") for b in BATCHES}
        lacking = [f"{b}.nc: {v}" for b, names in BATCH_VARIABLES.items() for v in names
                   if v not in batches[b]]  # fmt: skip
        if lacking:
            parser.error(
                f"--redraw needs every variable the claims read; {data} lacks "
                f"{', '.join(lacking)} (written by an older version): simulate again without "
                "--redraw"
            )
        fig_data = {n: hj.read_dataset(out / f"{n}.nc") for n in FIGURES}
        quick = bool(batches["main"].attrs.get("quick", 0))
    else:
        settings = QUICK if args.quick else FULL
        quick = settings.quick
        log(f"simulating {len(BATCHES)} batches ({'quick' if quick else 'full'} settings)")
        batches = simulate_all(settings, log=log, gains=args.gains)
        for b, ds in batches.items():
            ds.attrs["quick"] = int(quick)
            hj.write_dataset(ds, data / f"{b}.nc")
        log(f"wrote {', '.join(f'data/{b}.nc' for b in BATCHES)}")
        fig_data = {}
        for n in FIGURES:
            fig_data[n] = figure_dataset(batches["main"], n)
            hj.write_dataset(fig_data[n], out / f"{n}.nc")
        log(f"wrote the {len(FIGURES)} figure datasets figNN.nc")

    gains = batch_gains(batches["main"])
    copies = args.readme_copies
    if copies:
        README_DIR.mkdir(parents=True, exist_ok=True)
    for n in FIGURES:
        fig = DRAW[n](fig_data[n])
        _label_gains(fig, gains)
        fig.savefig(out / f"{n}.png", dpi=150)
        fig.savefig(out / f"{n}.pdf")
        if copies:
            fig.savefig(README_DIR / f"{n}.png", dpi=README_DPI)
        import matplotlib.pyplot as plt

        plt.close(fig)
    log(f"drew {len(FIGURES)} figures (PNG, PDF){' and the README copies' if copies else ''}")

    rows = compute_claims(batches)
    text = claims_markdown(rows, gains)
    (out / "claims.md").write_text(text)
    log("claims report:")
    print(text.split("<!-- claims-json")[0], flush=True)
    if copies:
        from ._readme import write_figures_md

        write_figures_md(rows, README_DIR.parent / "FIGURES.md", gains)
        log("wrote paper_figures/FIGURES.md")
    log(f"done: total {time.perf_counter() - t_start:.1f} s")
    return 0
