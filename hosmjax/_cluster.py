r"""Monte Carlo studies on a Dask cluster (`dask.distributed`): every chunk a task.

A study outgrows one machine long before it needs a device mesh: its chunks are
independent. So a cluster run hands them to an existing engine instead of a scheduler of the
project's own. `run_study_dask` plans the chunks as `run_study` does, submits one task per
chunk that is not on disk yet, and merges the chunk files when every task is done:

- a task (`_chunk_task`) runs on a worker process: it simulates its chunk with the worker's
  local devices and writes the chunk's files atomically (`run_chunk`); a chunk whose file is
  already there is not computed again, so a task that Dask runs twice writes nothing twice;
- each worker compiles a chunk program once and reuses it for every chunk of the same group
  (the program is cached in the worker process); JAX's persistent compilation cache
  (``compile_cache``, by default ``OUT/jax_cache``) lets a new worker, or the next study of
  the same shape, load the compiled program instead of compiling it;
- a task whose worker dies is rerun on another worker (``retries``, Dask's own); the study
  directory is the record, as for `run_study`: a client that dies loses nothing finished,
  and the study resumes (``resume=True``) from its chunk files, on a cluster or not;
- the progress bar counts the finished cases of every worker (cases per second, time left).

`dask[distributed]` is an optional dependency (``pip install hosmjax[cluster]``); the
single-machine path needs nothing of it. For a batch system, `dask-jobqueue` starts the
workers as jobs (README, "Monte Carlo on a cluster").
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
from pathlib import Path

import jax
import xarray as xr

from ._compile import COMPILE_CACHE
from ._montecarlo import (
    _done_ranges,
    _missing,
    merge_chunks,
    pending_chunks,
    prepare_output,
    read_gains_record,
    read_results,
    run_chunk,
    study_and_gains,
)
from ._study import Study, parse_study

try:
    import distributed
except ImportError:  # the optional extra is not installed
    distributed = None


def _require_dask():
    if distributed is None:
        raise ImportError(
            "a cluster run needs Dask: pip install 'hosmjax[cluster]' (dask[distributed])"
        )


def _chunk_task(
    study_text: str, out: str, start: int, stop: int, chunk_size: int, gains: dict | None,
    compile_cache: str | None,
) -> dict:  # fmt: skip
    """One chunk on a worker: float64 and the persistent compilation cache switched on in
    the worker process (it runs nothing but these tasks), then `run_chunk` on every local
    device. Returns the chunk's range, whether it was computed here, the worker's process id
    and the task's wall time."""
    jax.config.update("jax_enable_x64", True)
    if compile_cache is not None:
        jax.config.update("jax_compilation_cache_dir", compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    t0 = time.perf_counter()
    study = parse_study(study_text)
    n_devices = jax.local_device_count()
    computed = run_chunk(study, out, start, stop, chunk_size, n_devices, gains=gains)
    return dict(start=start, stop=stop, computed=computed, pid=os.getpid(),
                seconds=time.perf_counter() - t0)  # fmt: skip


@contextlib.contextmanager
def cluster_client(scheduler: str | None = None, local_workers: int | None = None):
    """A `distributed.Client` (context manager): of the running scheduler at `scheduler`
    (``tcp://HOST:PORT``, e.g. one that `dask-jobqueue` started), or of a `local_cluster`
    of `local_workers` worker processes, closed on exit."""
    _require_dask()
    if (scheduler is None) == (local_workers is None):
        raise ValueError("cluster_client: give a scheduler address or a number of local workers")
    if scheduler is not None:
        with distributed.Client(scheduler) as client:
            yield client
        return
    if local_workers < 1:
        raise ValueError(f"local_workers must be >= 1; got {local_workers}")
    with local_cluster(local_workers) as cluster, distributed.Client(cluster) as client:
        yield client


def local_cluster(n_workers: int, **kwargs):
    """A `distributed.LocalCluster` of `n_workers` worker processes with one thread each
    (JAX runs its own threads inside a worker), its dashboard on a free port."""
    _require_dask()
    kwargs = dict(n_workers=n_workers, threads_per_worker=1, processes=True,
                  dashboard_address=":0", **kwargs)  # fmt: skip
    return distributed.LocalCluster(**kwargs)


def run_study_dask(
    study: Study | str | os.PathLike,
    out: str | os.PathLike,
    client,
    *,
    chunk_size: int = 256,
    resume: bool = False,
    force: bool = False,
    progress: bool = False,
    gains=None,
    retries: int = 3,
    compile_cache: str | os.PathLike | None = None,
    on_chunk=None,
) -> xr.Dataset:
    """Run (or resume) a study into `out` with its chunks as tasks of the Dask `client`
    (a `distributed.Client`, of a `LocalCluster` or of a running scheduler); returns the
    merged dataset, the same as `run_study`'s to rounding (the same chunk programs).

    `out` must be a directory every worker sees (a shared file system on a cluster). The
    options are `run_study`'s; `retries`: how often Dask reruns a task whose worker died;
    `compile_cache`: the workers' persistent compilation cache (default ``OUT/jax_cache``);
    `on_chunk`: None, or a function called on the client with each finished task's record
    (`_chunk_task`'s dict) as it arrives. An exception on the client (Ctrl-C) cancels the
    tasks not yet finished and propagates. The chunk files do not record how they were
    computed: a study started here resumes with `run_study` and the other way round."""
    _require_dask()
    study, record = study_and_gains(study, gains, chunk_size)
    if retries < 0:
        raise ValueError(f"retries must be >= 0; got {retries}")
    out = Path(out).resolve()
    if prepare_output(out, study, resume, force, record):
        return read_results(out)
    record = read_gains_record(out)
    cache = str(out / COMPILE_CACHE if compile_cache is None else Path(compile_cache).resolve())
    todo, bar = pending_chunks(study, out, chunk_size, progress)
    run = uuid.uuid4().hex[:8]  # task keys of this call (a resumed study submits anew)
    futures = [
        client.submit(_chunk_task, study.text, str(out), a, b, chunk_size, record, cache,
                      key=f"hosmjax-chunk-{a:08d}-{b:08d}-{run}", retries=retries,
                      pure=False)  # fmt: skip
        for a, b in todo
    ]
    try:
        for future in distributed.as_completed(futures):
            row = future.result()
            if on_chunk is not None:
                on_chunk(row)
            if bar is not None:
                bar.update(row["stop"] - row["start"])
    except BaseException:
        # an interrupted client (Ctrl-C, an error) takes its tasks back: what is finished is
        # on disk, and a resumed study computes the rest
        client.cancel(futures)
        raise
    finally:
        if bar is not None:
            bar.close()
    missing = _missing(0, study.n_cases, _done_ranges(out / "chunks"))
    if missing:  # pragma: no cover - every task returned after writing its file
        raise RuntimeError(f"the cluster finished without the chunks {missing[:3]} of {out}")
    return merge_chunks(out)


__all__ = ["COMPILE_CACHE", "cluster_client", "local_cluster", "run_study_dask"]
