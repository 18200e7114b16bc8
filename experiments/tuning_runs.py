"""Tuning runs side by side: the best exact training objective of each run against wall
time, read from the histories that `hosmjax tune` writes (`OUT/history_METHOD.json`), with
the values at fixed times and each run's held-out row (`OUT/comparison.md`'s, from the run's
`tuning.json`). Plots them (`hosmjax.plot_convergence`), prints a table and writes JSON.

    python experiments/tuning_runs.py --out docs/figures/tuning_hybrid_per_axis \\
        --run gradient=RUN1/history_gradient.json --run "CMA-ES"=RUN2/history_cma.json \\
        --run hybrid=RUN3/history_hybrid.json

Each `--run LABEL=FILE` names one history; its run's `tuning.json`, where the history's
directory holds one, gives the held-out p95 gain of the method over the paper's gains.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import hosmjax as hj

TIMES = (60.0, 100.0, 150.0, 200.0, 250.0, 300.0, 450.0, 600.0)


def _run(spec: str) -> tuple[str, Path]:
    label, sep, path = spec.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"--run must be LABEL=FILE; got {spec!r}")
    return label, Path(path)


def _held_out(history: Path) -> dict | None:
    """The run's held-out row of the history's method, from `tuning.json` beside it."""
    summary = history.parent / "tuning.json"
    if not summary.exists():
        return None
    method = history.stem.removeprefix("history_")
    rows = json.loads(summary.read_text())["held_out"]
    return next((r for r in rows if r["design"] == method), None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=_run, action="append", required=True, help="LABEL=FILE")
    p.add_argument("--out", required=True, help="output stem (STEM.png, STEM.json)")
    a = p.parse_args(argv)
    histories, table = {}, []
    for label, path in a.run:
        try:
            hist = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            p.error(f"--run {label}: cannot read {path}: {exc}")
        histories[label] = hist
        wall = np.array([r["wall"] for r in hist])
        best = np.minimum.accumulate([r["train"] for r in hist])
        at = {f"{t:g}": float(best[wall <= t][-1]) for t in TIMES
              if wall[0] <= t <= wall[-1] + 5.0}  # fmt: skip
        row = dict(run=label, iterations=len(hist) - 1, wall=float(wall[-1]),
                   best_train=float(best[-1]), train_at=at)  # fmt: skip
        held = _held_out(path)
        if held is not None:
            row.update(p95_gain=held["rms_p95_gain"], chattering_ratio=held["chattering_ratio"],
                       failure_rate=held["failure_rate"])  # fmt: skip
        table.append(row)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    hj.plot_convergence(histories, out)
    out.with_suffix(".json").write_text(json.dumps(table, indent=1))
    times = [f"{t:g}" for t in TIMES if any(f"{t:g}" in r["train_at"] for r in table)]
    print("| run | rows | " + " | ".join(f"best at {t} s" for t in times)
          + " | held-out p95 gain (TV / paper) |")  # fmt: skip
    print("|---|---|" + "---|" * len(times) + "---|")
    for r in table:
        cells = [f"{r['train_at'][t]:.3e}" if t in r["train_at"] else "" for t in times]
        gain = (f"{r['p95_gain']:.2f}x ({r['chattering_ratio']:.3f})" if "p95_gain" in r
                else "")  # fmt: skip
        print(f"| {r['run']} | {r['iterations']} | " + " | ".join(cells) + f" | {gain} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
