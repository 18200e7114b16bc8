"""Peak memory of a Monte Carlo study against its number of cases: the study of
`sweeps/montecarlo_10k.toml` at 10,000 and 100,000 cases (a short horizon, so that the
100,000 cases run in minutes; memory is set by the chunk, not by the horizon's length, as
no trajectory is kept), each run in a fresh process; peak resident memory from
`getrusage`. Prints a table and writes JSON.

    python experiments/montecarlo_memory.py --out results/mc_memory
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

STUDY = Path(__file__).resolve().parents[1] / "sweeps" / "montecarlo_10k.toml"

CHILD = r"""
import json, resource, sys, time
import jax
import hosmjax as hj
jax.config.update("jax_enable_x64", True)

text, out, chunk = sys.argv[1], sys.argv[2], int(sys.argv[3])
study = hj.parse_study(text)
t0 = time.perf_counter()
hj.run_study(study, out, chunk_size=chunk, progress=False)
wall = time.perf_counter() - t0
ds = hj.read_results(out)
print(json.dumps(dict(cases=int(ds.case.size), wall_s=wall,
      peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
"""


def study_text(cases: int, duration: float) -> str:
    text = STUDY.read_text()
    text = re.sub(r"(?m)^cases = \d+", f"cases = {cases}", text, count=1)
    text = re.sub(r"(?m)^duration = [0-9.e+-]+", f"duration = {duration}", text, count=1)
    return text + "\n[metrics]\nsettle_time = 0.0\n" if "[metrics]" not in text else text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cases", type=int, nargs="+", default=[10_000, 100_000])
    p.add_argument("--duration", type=float, default=0.1)
    p.add_argument("--chunk-size", type=int, default=512)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in a.cases:
        run_dir = out / f"cases_{n}"
        t0 = time.perf_counter()
        res = subprocess.run(
            [sys.executable, "-c", CHILD, study_text(n, a.duration), str(run_dir),
             str(a.chunk_size)],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        row = json.loads(res.stdout.strip().splitlines()[-1])
        row["process_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"{n:8d} cases  peak RSS {row['peak_rss_mib']:8.1f} MiB  "
              f"study {row['wall_s']:7.1f} s", flush=True)  # fmt: skip
    if len(rows) >= 2:
        ratio = rows[-1]["peak_rss_mib"] / rows[0]["peak_rss_mib"]
        print(f"peak memory ratio {rows[-1]['cases']} / {rows[0]['cases']} cases: {ratio:.2f}")
    record = dict(rows=rows, duration=a.duration, chunk_size=a.chunk_size)
    (out / "memory.json").write_text(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
