"""Worker plugins of the local clusters that hksmooth starts (imports ``distributed``: load it lazily)."""

from __future__ import annotations

import signal
import threading

from distributed import WorkerPlugin

__all__ = ["IgnoreInterrupt"]


class IgnoreInterrupt(WorkerPlugin):
    """SIGINT is ignored in the worker processes.

    Ctrl-C on a terminal signals the whole foreground process group; the
    workers leave it to the process that started them, which cancels the
    tasks, writes the manifest and stops the cluster in order (instead of
    every worker printing a traceback).  Workers restarted by their nanny get
    the plugin again.
    """

    def setup(self, worker):
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
