"""Peak memory of the reverse-mode tuning gradient: 256 cases of the default tuning study
(`sweeps/tuning.toml`) over 20 s at dt = 1e-3, `jax.checkpoint` over scan segments.

Reports XLA's memory analysis of the compiled gradient program (arguments, outputs and
temporaries: the tape of the segment boundaries and of one segment being recomputed) for
several segment lengths, and, with `--run`, the process's peak resident memory after one
evaluation. Prints a table and writes JSON.

    python experiments/tuning_memory.py --out results/tuning_memory.json --run
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

import hosmjax as hj

STUDY = Path(__file__).resolve().parents[1] / "sweeps" / "tuning.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cases", type=int, default=256)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--segments", type=int, nargs="+", default=[100])
    p.add_argument("--run", action="store_true", help="also evaluate the gradient once")
    a = p.parse_args(argv)
    text = re.sub(r"(?m)^cases = \d+", f"cases = {a.cases}", STUDY.read_text(), count=1)
    text = re.sub(r"(?m)^duration = [0-9.e+-]+", f"duration = {a.duration}", text, count=1)
    opts, study = hj.parse_tuning(text)
    loop, cases, config = hj.study_batch(study, np.arange(a.cases))
    gains = hj.TunableGains.paper()
    params, frozen = eqx.partition(gains, hj.tune_mask())
    rows = []
    for segment in a.segments:
        tuner = hj.Tuner(
            base=loop, config=config, weights=hj.ObjectiveWeights(), mode="reverse",
            segment=segment, smoothing=opts["smoothing"],
        )  # fmt: skip
        fn = jax.jit(lambda p_, c, t=tuner: t.value_and_grad(p_, frozen, c))
        t0 = time.perf_counter()
        compiled = fn.lower(params, cases).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        row = dict(
            segment=segment, cases=a.cases, duration=a.duration, n_steps=config.n_steps,
            compile_s=compile_s, temp_bytes=int(mem.temp_size_in_bytes),
            argument_bytes=int(mem.argument_size_in_bytes),
            output_bytes=int(mem.output_size_in_bytes),
        )  # fmt: skip
        estimate = (row["temp_bytes"] + row["argument_bytes"] + row["output_bytes"]) / 2**20
        print(f"segment {segment:5d}: XLA peak estimate {estimate:9.1f} MiB, compile "
              f"{compile_s:6.1f} s", flush=True)  # fmt: skip
        if a.run:
            t0 = time.perf_counter()
            value, _ = jax.block_until_ready(compiled(params, cases))
            row["run_s"] = time.perf_counter() - t0
            row["value"] = float(value)
            row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append(row)
        if a.run:
            print(f"segment {segment:5d}: run {row['run_s']:6.1f} s, process peak RSS "
                  f"{row['peak_rss_mib']:8.1f} MiB (compilation included)", flush=True)  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
