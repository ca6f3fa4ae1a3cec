"""Where the batches of replications run: a local process pool or a Dask cluster.

Both executors have the same small interface (``submit``, ``wait``,
``result``, ``recover``, ``cancel``, ``close``) so the sweep driver does not
care which one it talks to. Results do not depend on the executor: every
replication's seed is fixed before submission (:func:`cosim.montecarlo.sweep.replication_seed`)
and every result is stored under its (point, replication) key, whatever the
completion order.

* :class:`LocalExecutor`: :class:`concurrent.futures.ProcessPoolExecutor`
  with K worker processes, each with one BLAS / OpenMP thread, as Dask does
  for its workers (two P1 solvers with two OpenBLAS threads each on two cores
  run 20 % slower): ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and
  ``MKL_NUM_THREADS`` are set to 1 unless already set (for libraries loaded
  later), and the OpenBLAS copies already loaded (numpy's, scipy's,
  CasADi's) are told so through ``*openblas_set_num_threads``. On Linux the
  workers are forked from the parent after it has imported SimPy and CasADi
  (they start warm, and any main module works, even one read from stdin);
  when the parent runs other Python threads (say, a Dask client), which
  makes forking unsafe, from a ``forkserver``; elsewhere by ``spawn``.
  Workers ignore SIGINT, so Ctrl-C is handled by the parent alone.
* :class:`DaskExecutor`: a ``distributed.Client`` on an existing scheduler
  (``address``; the workers must have cosim installed) or, without one, on a
  ``distributed.LocalCluster`` started and stopped here (processes, K
  workers, one thread each, no dashboard, no statistical profiler, see
  :data:`LOCAL_CLUSTER_CONFIG`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from typing import Any

from cosim.errors import InputError
from cosim.montecarlo.address import HANDSHAKE_TIMEOUT, probe
from cosim.montecarlo.worker import run_batch, warm_up

#: modules the forkserver imports once, so that workers start warm
PRELOAD = ("cosim.montecarlo.worker", "cosim.engine.loop")
#: one BLAS / OpenMP thread per worker process
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads(n: int = 1) -> int:
    """Set every OpenBLAS loaded in this process to ``n`` threads (Linux; best effort).

    Returns how many libraries were set.
    """
    import ctypes

    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln}
    except OSError:
        return 0
    done = 0
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                    "scipy_openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                done += 1
                break
    return done


#: Dask configuration of the LocalCluster started by cosim. Measured on the P1 loop: the
#: statistical profiler (a stack sample every 10 ms) and the default
#: MALLOC_TRIM_THRESHOLD_ = 64 KiB of the worker environment make each replication
#: 10-20 % slower; one BLAS / OpenMP thread per worker is kept from Dask's defaults.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ": {
        "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}


#: Linux prctl option: the signal a process gets when its parent dies
PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int | None = None) -> str:
    """End this process when ``parent`` (the pid that started it; None: the current
    parent) ends; returns how ("pdeathsig" or "watch").

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (the kernel kills the worker
    when the process that forked it ends; a forkserver's worker dies with the
    forkserver, which ends with the pool's owner); elsewhere, or if prctl
    fails, a daemon thread that polls the parent pid every 0.5 s. Either way
    a worker whose parent is already gone exits at once.
    """
    parent = os.getppid() if parent is None else parent
    how = "watch"
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
                how = "pdeathsig"
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)
    if how == "watch":
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, name="cosim-parent-watch", daemon=True).start()
    return how


def _init_worker(parent: int | None) -> None:
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the parent's handler, if forked
    warm_up()
    limit_blas_threads(1)


class LocalExecutor:
    """A process pool of ``workers`` processes (default: ``os.cpu_count()``)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = int(workers or os.cpu_count() or 1)
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")
        methods = mp.get_all_start_methods()
        if sys.platform.startswith("linux") and threading.active_count() == 1:
            self._method = "fork"
            warm_up()  # inherited by the forked workers
        elif "forkserver" in methods:
            self._method = "forkserver"
            mp.get_context("forkserver").set_forkserver_preload(list(PRELOAD))
        else:
            self._method = "spawn"
        self.generation = 0
        self.pool = self._new_pool()

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        # a worker's parent: this process (fork, spawn) or the forkserver
        parent = os.getpid() if self._method != "forkserver" else None
        return cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context(self._method),
                                      initializer=_init_worker, initargs=(parent,))

    def submit(self, payload: dict[str, Any]) -> Any:
        """Start one batch; returns a handle for :meth:`wait` and :meth:`result`."""
        fut = self.pool.submit(run_batch, payload)
        fut.cosim_generation = self.generation  # type: ignore[attr-defined]
        return fut

    def wait(self, handles: list[Any], timeout: float) -> list[Any]:
        """The handles that are done (waits at most ``timeout`` s for the first)."""
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return list(done)

    @staticmethod
    def result(handle: Any) -> list[dict[str, Any]]:
        """The outcomes of a finished batch (raises if its worker died)."""
        return handle.result()

    def recover(self, handle: Any) -> None:
        """After ``handle`` failed with a broken pool: start a fresh pool (once per break)."""
        if getattr(handle, "cosim_generation", -1) != self.generation:
            return
        if isinstance(handle.exception(), cf.process.BrokenProcessPool):
            self._terminate()
            self.pool = self._new_pool()
            self.generation += 1

    def cancel(self, handles: list[Any]) -> None:
        """Cancel batches that have not started."""
        for h in handles:
            h.cancel()

    def _terminate(self) -> None:
        # the pool's own worker processes (the only ones this ends), taken before shutdown
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()

    def close(self, *, abort: bool = False) -> None:
        """Shut the pool down; ``abort``: also stop the running batches."""
        if abort:
            self._terminate()
        else:
            self.pool.shutdown(wait=True)


class DaskExecutor:
    """Batches as Dask tasks on ``address`` or on a LocalCluster of ``workers`` processes."""

    name = "dask"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        import logging

        try:
            import distributed
        except ImportError as exc:  # pragma: no cover - the [dask] extra
            raise RuntimeError("--executor dask needs dask[distributed] "
                               "(pip install 'cosim[dask]')") from exc
        self._distributed = distributed
        self.workers = int(workers or os.cpu_count() or 1)
        self.cluster = None
        if address is None:
            import dask

            with dask.config.set(LOCAL_CLUSTER_CONFIG):
                self.cluster = distributed.LocalCluster(
                    n_workers=self.workers, threads_per_worker=1, processes=True,
                    dashboard_address=None, silence_logs=logging.ERROR)
            self.client = distributed.Client(self.cluster)
        else:
            probe(address)  # a Dask scheduler's handshake within 10 s, or an OSError
            try:
                self.client = distributed.Client(address, timeout=HANDSHAKE_TIMEOUT)
            except (ValueError, TypeError) as exc:  # a malformed address: a connection failure
                raise OSError(f"bad scheduler address: {exc}") from None
        self.client.run(warm_up)
        self._n = 0

    def submit(self, payload: dict[str, Any]) -> Any:
        """Start one batch; returns its future."""
        self._n += 1
        key = f"cosim-batch-{payload['point']}-{payload['tasks'][0][0]}-{self._n}"
        return self.client.submit(run_batch, payload, pure=False, key=key)

    def wait(self, handles: list[Any], timeout: float) -> list[Any]:
        """The futures that are done (waits at most ``timeout`` s for the first)."""
        try:
            res = self._distributed.wait(handles, timeout=timeout,
                                         return_when="FIRST_COMPLETED")
        except TimeoutError:
            return [h for h in handles if h.done()]
        return list(res.done)

    @staticmethod
    def result(handle: Any) -> list[dict[str, Any]]:
        """The outcomes of a finished batch (raises if it failed on the cluster)."""
        return handle.result()

    def recover(self, handle: Any) -> None:
        """Nothing to do: the scheduler replaces dead workers itself."""

    def cancel(self, handles: list[Any]) -> None:
        """Cancel the futures."""
        if handles:
            self.client.cancel(handles)

    def close(self, *, abort: bool = False) -> None:  # noqa: ARG002 - same interface
        """Close the client and the LocalCluster started here."""
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def make_executor(kind: str, workers: int | None = None,
                  scheduler: str | None = None) -> LocalExecutor | DaskExecutor:
    """``"local"`` or ``"dask"`` (``scheduler``: address of an existing cluster)."""
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "dask":
        return DaskExecutor(workers, scheduler)
    raise InputError(f"executor: must be 'local' or 'dask', got {kind!r}")
