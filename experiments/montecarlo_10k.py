"""The 10,000-case Monte Carlo study of the 60 s paper loop at dt = 1e-3 (plant parameter
uncertainty + the paper's disturbances with random amplitudes and phases,
`sweeps/montecarlo_10k.toml`): wall time, cases/s and peak memory.

    python experiments/montecarlo_10k.py --out runs/mc10k            # all 10,000 cases
    python experiments/montecarlo_10k.py --out runs/mc10k_256 --cases 256 --chunk-size 64

`--cases N` runs the first N cases of the same study (same samples: case i depends only on
the seed and i) and extrapolates the wall time to 10,000 cases. The first chunk includes
the compilation; the throughput is also reported without it.
"""

from __future__ import annotations

import argparse
import re
import resource
import time
from pathlib import Path

import jax

from hosmjax import load_study, parse_study, report, run_study

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

CHUNK_NAME = re.compile(r"cases_(\d+)_(\d+)\.nc$")
STUDY = Path(__file__).resolve().parents[1] / "sweeps" / "montecarlo_10k.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cases", type=int, default=None, help="run only the first N cases")
    p.add_argument("--chunk-size", type=int, default=256)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--force", action="store_true")
    args = p.parse_args(argv)

    full = load_study(STUDY)
    study = full
    if args.cases is not None:
        text = STUDY.read_text().replace(
            f"cases = {full.cases}", f"cases = {args.cases}", 1
        )
        study = parse_study(text)
    t0 = time.perf_counter()
    start = time.time()
    run_study(study, args.out, chunk_size=args.chunk_size, resume=args.resume,
              force=args.force, progress=True)  # fmt: skip
    # the chunks this run wrote, by their files' modification times (one file per chunk,
    # written when the chunk is finished), as (seconds since the start, cases)
    times = sorted(
        (p.stat().st_mtime - start, int(m[2]) - int(m[1]))
        for p in (Path(args.out) / "chunks").glob("cases_*.nc")
        if (m := CHUNK_NAME.search(p.name)) and p.stat().st_mtime >= start
    )
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    n = study.n_cases
    print(f"{n} cases in {wall:.1f} s: {n / wall:.2f} cases/s (including compilation)")
    if len(times) >= 2:
        steady = (times[-1][0] - times[0][0]) / sum(c for _, c in times[1:])
        compile_and_first = times[0][0]
        print(f"steady state: {steady:.3f} s/case, {1 / steady:.2f} cases/s "
              f"(first chunk incl. compilation: {compile_and_first:.1f} s)")  # fmt: skip
        est = compile_and_first + steady * full.n_cases
        print(f"extrapolated to {full.n_cases} cases: {est:.0f} s ({est / 3600:.2f} h)")
    g = study.groups()[0]
    steps = n * float(g["simulation.duration"]) / float(g["simulation.dt"])
    print(f"{wall / steps * 1e6:.2f} us per case-step (including compilation)")
    print(f"peak memory (ru_maxrss): {peak_mb:.0f} MiB")
    table, _ = report(args.out, plots=False)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
