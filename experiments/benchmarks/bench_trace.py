r"""Tracing, lowering and XLA compile time of the library's three kinds of closed-loop
program, read from JAX's compilation log (`jax_log_compiles`):

- ``loop``: `simulate_batch` of `paper_loop()` on scenarios (b) and (c), 0.05 s at dt = 1 ms;
- ``montecarlo``: the chunk program of a 3-case study with a noise grid (`run_study` of
  `sweeps/trace_bench.toml`);
- ``gradient``: the reverse-mode gradient of the tuning objective (`Tuner.value_and_grad`),
  2 cases x 0.2 s at dt = 2 ms.

One kind per process, so that nothing is cached from an earlier program; compare two trees
by running the same command with each on ``PYTHONPATH``, interleaved:

    .venv/bin/python experiments/benchmarks/bench_trace.py --kind montecarlo

Prints one line (seconds) and, with ``--json``, writes it. The tracing time is the longest
"Finished tracing" entry of each jitted program (the nested jits' entries are inside it).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import re
import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

import hosmjax as hj

STUDY = Path(__file__).resolve().parents[2] / "sweeps" / "trace_bench.toml"


def run(kind: str) -> str:
    """Run the program of `kind` once (traced, compiled and run); a hash of its results."""
    if kind == "loop":
        cases = hj.stack_cases([hj.paper_case("b"), hj.paper_case("c")])
        config = hj.SimulationConfig(dt=1e-3, duration=0.05, log_every=10)
        out = hj.simulate_batch(loop=hj.paper_loop(), cases=cases, config=config)
    elif kind == "montecarlo":
        out = hj.run_study(hj.load_study(STUDY), tempfile.mkdtemp(), chunk_size=3)
        out = [out[name].values for name in sorted(out.data_vars)]
    else:
        cases = hj.stack_cases([hj.paper_case("b"), hj.paper_case("c")])
        config = hj.SimulationConfig(dt=2e-3, duration=0.2, log_every=1)
        tuner = hj.Tuner(base=hj.paper_loop(), config=config,
                         weights=hj.ObjectiveWeights(settle=0.1))  # fmt: skip
        params, frozen = eqx.partition(hj.TunableGains.paper(), eqx.is_inexact_array)
        out = eqx.filter_jit(tuner.value_and_grad)(params, frozen, cases)
    leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(out)]
    return hashlib.sha1(b"".join(a.tobytes() for a in leaves if a.dtype != object)).hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kind", choices=("loop", "montecarlo", "gradient"), default="loop")
    p.add_argument("--json", default=None, help="write the line's numbers to this file")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_log_compiles", True)
    log = io.StringIO()
    handler = logging.StreamHandler(log)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    t0 = time.perf_counter()
    digest = run(args.kind)
    wall = time.perf_counter() - t0
    logger.removeHandler(handler)
    text = log.getvalue()

    def seconds(pattern: str) -> list[float]:
        return [float(x) for x in re.findall(pattern + r" in ([0-9.e+-]+) sec", text)]

    # a program's tracing entry includes those of the jits nested in it: count each jitted
    # program's own (the ones of at least 0.3 s are the closed loops')
    tracing = sum(t for t in seconds(r"Finished tracing \S+ for jit") if t >= 0.3)
    row = dict(kind=args.kind, trace_s=tracing,
               lower_s=sum(seconds(r"Finished jaxpr to MLIR module conversion \S+")),
               xla_compile_s=sum(seconds(r"Finished XLA compilation of \S+")),
               wall_s=wall, results_sha1=digest[:12])  # fmt: skip
    print(f"{row['kind']:10s} trace {row['trace_s']:6.2f} s  lower {row['lower_s']:5.2f} s  "
          f"XLA compile {row['xla_compile_s']:6.2f} s  whole call {wall:6.2f} s  "
          f"results {row['results_sha1']}")  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
