"""Monte Carlo on a Dask cluster (`hosmjax._cluster`): a `LocalCluster` of worker processes
gives the single-process dataset, survives a worker killed with SIGKILL mid-study, and
computes every chunk once."""

import os
import signal
import threading
import time

import numpy as np
import pytest
import xarray as xr

import hosmjax as hj
from hosmjax._cli import parse_cluster
from hosmjax._cluster import local_cluster, run_study_dask

distributed = pytest.importorskip("distributed")

# 12 cases of 1 s at dt = 5 ms (half of them fail), 2 logged; 6 chunks of 2 cases
STUDY = """
[study]
name = "cluster"
cases = 6
seed = 4
scenario = "b"
log_cases = 2

[simulation]
dt = 0.005
duration = 1.0

[metrics]
settle_time = 0.5

[plant]
m = {dist = "normal", mean = 2.0, std = 0.1}

[disturbance.sinusoid]
switch_time = 0.3

[initial]
estimate_scale = {grid = [1.0, 200.0]}
"""
CHUNK = 2
# the workers load the programs the test process compiled from the run's compilation cache
# (conftest.py); without one they keep their own in the study's directory
CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("single") / "ref"
    return hj.run_study(hj.parse_study(STUDY), out, chunk_size=CHUNK)


@pytest.fixture(scope="module")
def client():
    with local_cluster(2) as cluster, distributed.Client(cluster) as c:
        yield c


def _chunk_files(out):
    return sorted(p.name for p in (out / "chunks").iterdir() if p.suffix == ".nc")


def _same(ds, ref):
    """Equal datasets: the same chunk programs run on the workers (the study text and the
    version attributes aside, which are the same by construction)."""
    xr.testing.assert_identical(ds.drop_attrs(), ref.drop_attrs())
    assert ds.attrs["study_toml"] == ref.attrs["study_toml"]


def test_two_workers_give_the_single_process_dataset(reference, client, tmp_path):
    rows = []
    ds = run_study_dask(hj.parse_study(STUDY), tmp_path / "run", client, chunk_size=CHUNK,
                        on_chunk=rows.append, compile_cache=CACHE)  # fmt: skip
    _same(ds, reference)
    assert np.any(ds.status.values != 0) and np.any(ds.status.values == 0)  # both kinds
    assert len(rows) == 6 and all(r["computed"] for r in rows)
    assert len({r["pid"] for r in rows}) == 2  # both workers took chunks
    files = _chunk_files(tmp_path / "run")
    assert len(files) == 6 + 1, files  # the cases of 6 chunks, the traces of the first
    assert not list((tmp_path / "run" / "chunks").glob("*.partial"))
    # a finished study is returned as it is; a resumed one computes nothing again
    again = run_study_dask(hj.parse_study(STUDY), tmp_path / "run", client, chunk_size=CHUNK,
                           resume=True, compile_cache=CACHE)  # fmt: skip
    _same(again, reference)


@pytest.mark.slow  # a second cluster of two workers, each starting JAX
def test_a_worker_killed_mid_study_and_the_study_finishes(reference, tmp_path):
    """SIGKILL one of two workers once the first chunk is written: Dask reruns its task on
    the other worker (or on the nanny's restart), the study finishes with the
    single-process dataset, and every chunk file is written once."""
    out = tmp_path / "run"
    writes, killed = [], []
    with local_cluster(2) as cluster, distributed.Client(cluster) as c:
        victim = next(iter(c.run(os.getpid).values()))

        def kill_when_started():
            deadline = time.time() + 300
            while time.time() < deadline:
                done = list((out / "chunks").glob("cases_*.nc")) if out.exists() else []
                if done:
                    os.kill(victim, signal.SIGKILL)
                    killed.append(len(done))
                    return
                time.sleep(0.02)

        killer = threading.Thread(target=kill_when_started, daemon=True)
        killer.start()
        ds = run_study_dask(hj.parse_study(STUDY), out, c, chunk_size=CHUNK,
                            on_chunk=writes.append, compile_cache=CACHE)  # fmt: skip
        killer.join(timeout=5)
        after = set(c.run(os.getpid).values())
    assert killed and killed[0] < 6  # killed while chunks were left
    assert victim not in after  # the worker died (its nanny started another process)
    _same(ds, reference)
    assert len(_chunk_files(out)) == 6 + 1
    assert not list((out / "chunks").glob("*.partial"))
    # every chunk reported, none computed twice (a chunk the victim wrote just before it died
    # is reported by its rerun as found on disk, not computed)
    assert {(r["start"], r["stop"]) for r in writes} == {(a, a + 2) for a in range(0, 12, 2)}
    computed = [(r["start"], r["stop"]) for r in writes if r["computed"]]
    assert len(computed) == len(set(computed))


def test_an_interrupted_client_resumes_on_one_machine(reference, client, tmp_path):
    """The client stops after two chunks (an exception in its loop, as Ctrl-C would): its
    other tasks are cancelled, the chunk files on disk are the record, and `run_study`
    resumes the study on one machine to the single-process dataset."""
    out = tmp_path / "run"
    seen = []

    def stop_after_two(row):
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study_dask(hj.parse_study(STUDY), out, client, chunk_size=CHUNK,
                       on_chunk=stop_after_two, compile_cache=CACHE)  # fmt: skip
    assert not (out / "results.nc").exists()
    done_before = len(list((out / "chunks").glob("cases_*.nc")))
    assert 2 <= done_before <= 6
    ds = hj.run_study(hj.parse_study(STUDY), out, chunk_size=CHUNK, resume=True)
    _same(ds, reference)


def test_cluster_spec_checks():
    assert parse_cluster("local:3") == 3
    for bad in ("local", "local:0", "slurm:2", "local:x"):
        with pytest.raises(ValueError, match="--cluster must be local:N"):
            parse_cluster(bad)
