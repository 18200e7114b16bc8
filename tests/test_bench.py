"""The benchmark suite behind `hosmjax bench` (a smoke run; slow: it compiles the full loop)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_quick_writes_the_table(tmp_path):
    out = tmp_path / "suite.json"
    cmd = [sys.executable, "-m", "hosmjax", "bench", "--quick", "--out", str(out),
           "--sections", "loop", "lie", "numpy"]  # fmt: skip
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert {r["n_cases"] for r in data["loop"]} == {1, 64}
    assert all(r["case_steps_per_s"] > 0 and r["compile_s"] > 0 for r in data["loop"])
    # the host is split into one device per core, and N = 64 uses them all
    assert max(r["n_devices"] for r in data["loop"]) == len(data["meta"]["devices"])
    assert data["lie"]["max_relative_difference"] < 1e-12
    assert data["speedup_vs_numpy"]["ratio"] > 0
