"""Dask clients for cohort work: a client given by the caller, a scheduler by address, or a local cluster.

hksmooth runs cohorts on Dask distributed (``dask`` and ``distributed``, both
dependencies), the engine that users already run on workstations and HPC
systems (``dask scheduler`` / ``dask worker``, or dask-jobqueue).  This module
is the only place that starts or connects to a cluster; everything else takes
a ``distributed.Client``.
"""

from __future__ import annotations

import contextlib
import logging
import re

from .._cpu import usable_cpus
from ..errors import InputDataError

__all__ = ["cohort_client", "default_n_workers", "dashboard_address", "import_distributed", "DASK_INSTALL_HINT",
           "check_not_starting_a_worker", "MAIN_GUARD_HINT"]

logger = logging.getLogger(__name__)

DASK_INSTALL_HINT = "the cohort tools need Dask: pip install dask distributed"

#: seconds to wait for a scheduler to answer and for its first worker
CONNECT_TIMEOUT = 30.0

#: why a script that starts a local cluster needs the main guard (said when a cluster fails to start)
MAIN_GUARD_HINT = (
    'in a script, put the call that starts the batch under `if __name__ == "__main__":` -- each worker of a '
    "local Dask cluster is a new Python process that imports the main script again, and without the guard "
    "that import runs the batch (and starts a cluster) again instead of starting the worker"
)

_ADDRESS = re.compile(r"^([a-z][a-z0-9+.-]*://)?[^\s/:]+(:\d+)?$|^[a-z][a-z0-9+.-]*://\[[0-9a-fA-F:]+\](:\d+)?$")


def import_distributed():
    """``distributed``, imported on first use (with an install hint if it is missing)."""
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ImportError(DASK_INSTALL_HINT) from exc
    return distributed


def check_not_starting_a_worker(what: str = "smooth_cohort") -> None:
    """Refuse to start cohort work while this process is a new worker importing the main script.

    A script without the ``if __name__ == "__main__":`` guard is imported
    again by every process that :mod:`multiprocessing` starts for a local
    cluster (Dask's nannies spawn their workers); the call at its top level
    would then run in each of them.
    """
    import multiprocessing

    if getattr(multiprocessing.current_process(), "_inheriting", False):  # multiprocessing's own test
        raise InputDataError(f"{what} was called while a new Dask worker process imported the main script; "
                             + MAIN_GUARD_HINT)


def default_n_workers() -> int:
    """Workers of a local cluster: the CPUs this process may run on."""
    return usable_cpus()


def dashboard_address(client):
    """The Dask dashboard's URL, or ``None`` when the scheduler serves none (bokeh missing locally)."""
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # pragma: no cover - the scheduler went away
        return None
    if "dashboard" not in services:
        return None
    if client.cluster is not None:  # a local cluster: the dashboard needs bokeh here
        try:
            import bokeh  # noqa: F401
        except ImportError:
            return None
    return client.dashboard_link


def _check_address(scheduler: str) -> str:
    text = str(scheduler).strip()
    if not text or not _ADDRESS.match(text):
        raise InputDataError(
            f"scheduler address {scheduler!r} is not an address; give it as tcp://HOST:PORT "
            "(printed by `dask scheduler`)"
        )
    return text


@contextlib.contextmanager
def cohort_client(client=None, *, scheduler=None, n_workers=None):
    """A ``distributed.Client`` for the duration of a ``with`` block.

    Parameters
    ----------
    client : distributed.Client, optional
        Used as it is and left open.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:port``, from ``dask
        scheduler`` or dask-jobqueue); connected to and disconnected from
        (the cluster itself keeps running).
    n_workers : int, optional
        Size of the local cluster started when neither ``client`` nor
        ``scheduler`` is given (default :func:`default_n_workers`): one
        process of one thread per worker, on 127.0.0.1, stopped on exit.

    Yields
    ------
    distributed.Client
    """
    if client is not None:
        if scheduler is not None or n_workers is not None:
            raise InputDataError("give client= or scheduler= / n_workers=, not both")
        yield client
        return
    if scheduler is not None and n_workers is not None:
        raise InputDataError("n_workers sizes a local cluster; a scheduler given by address has its own workers")
    distributed = import_distributed()
    if scheduler is not None:
        address = _check_address(scheduler)
        try:
            own = distributed.Client(address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise InputDataError(
                f"scheduler {address}: cannot connect ({exc}); check the address and that `dask scheduler` runs there"
            ) from None
        cluster = None
    else:
        n = default_n_workers() if n_workers is None else int(n_workers)
        if n < 1:
            raise InputDataError(f"n_workers must be at least 1, got {n_workers}")
        logger.info("starting a local Dask cluster of %d worker(s)", n, extra={"progress": True})
        import dask

        # the statistical profiler samples every worker thread each 10 ms: CPU that a
        # batch of short tasks on a busy machine does not spare (the dashboard keeps its
        # other pages)
        try:
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                cluster = distributed.LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=":0",
                )
        except (RuntimeError, OSError, TimeoutError) as exc:  # e.g. "Nanny failed to start"
            raise InputDataError(
                f"the local Dask cluster did not start ({type(exc).__name__}: {exc}); {MAIN_GUARD_HINT}"
            ) from exc
        own = distributed.Client(cluster)
        # Ctrl-C on a terminal signals the whole process group: the workers leave it
        # to this process, which cancels the tasks and stops them in order
        from .workers import IgnoreInterrupt

        own.register_plugin(IgnoreInterrupt(), name="hksmooth-ignore-sigint")
    try:
        if scheduler is not None:
            try:
                own.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
            except TimeoutError:
                raise InputDataError(
                    f"scheduler {scheduler}: no worker joined within {CONNECT_TIMEOUT:g} s; start `dask worker "
                    f"{scheduler}` (or submit dask-jobqueue jobs) first"
                ) from None
        n_now = len(own.scheduler_info().get("workers", {}))
        link = dashboard_address(own)
        logger.info(
            "Dask %s with %d worker(s)%s", f"scheduler {scheduler}" if scheduler else "local cluster", n_now,
            f"; dashboard {link}" if link else "", extra={"progress": True},
        )
        yield own
    finally:
        own.close()
        if cluster is not None:
            cluster.close()
