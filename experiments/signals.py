"""SIGINT/SIGTERM for the ``npgmv`` command line: raised as :class:`Interrupted` in the main
thread, at a point where raising is safe, and raised again until the program has handled it.

Only the standard library is imported here: the CLI installs the handlers before it imports
pydantic, NumPy or JAX.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

__all__ = ["Interrupted", "SignalGuard", "flush_std"]


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received (a ``KeyboardInterrupt``, so code that cleans up after Ctrl-C
    cleans up after SIGTERM too)."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


class SignalGuard:
    """SIGINT/SIGTERM -> :class:`Interrupted` raised in the main thread, until it is handled.

    Python runs a signal handler between two bytecodes of the main thread, wherever it is, also
    inside a garbage-collector callback (JAX registers one) or a ``__del__``, where an exception is
    printed as "Exception ignored" and dropped: the run then went on as if nothing happened. So
    after the first signal a watcher thread raises it again (``_thread.interrupt_main``) every
    0.2 s until :meth:`handled` is called, and a dropped :class:`Interrupted` is not printed.
    Inside an ``import`` it is not raised at all (see :func:`_importing`), only after it.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._handled = threading.Event()
        self._old: dict[int, Any] = {}
        self._old_hook = None
        self._watcher: threading.Thread | None = None

    def install(self) -> bool:
        if threading.current_thread() is not threading.main_thread():
            return False
        for sig in (signal.SIGINT, signal.SIGTERM):
            old = signal.getsignal(sig)
            if sig == signal.SIGINT and old is signal.SIG_IGN:
                continue  # a background job of a non-interactive shell: keep ignoring Ctrl-C
            self._old[sig] = old
            signal.signal(sig, self._handler)
        self._old_hook = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        return True

    def restore(self) -> None:
        self._handled.set()
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
        if self._old_hook is not None:
            sys.unraisablehook = self._old_hook
            self._old_hook = None

    def handled(self) -> None:
        """The interruption reached the top level: stop re-raising it."""
        self._handled.set()

    def _handler(self, signum, frame) -> None:
        if self._handled.is_set():
            if self.signum is not None:  # a second signal while stopping: stop now
                flush_std()
                os._exit(128 + self.signum)
            return
        if self.signum is None:
            self.signum = signum
            self._watcher = threading.Thread(target=self._rearm, name="npgmv-stop", daemon=True)
            self._watcher.start()
        if _importing(frame):
            return  # not inside an import (see _importing): the watcher raises it after
        raise Interrupted(self.signum)

    def _rearm(self) -> None:
        import _thread

        while not self._handled.wait(0.2):
            _thread.interrupt_main(self.signum)

    def _unraisable(self, args) -> None:
        if isinstance(args.exc_value, Interrupted):
            return  # dropped where it was raised; the watcher raises it again
        (self._old_hook or sys.__unraisablehook__)(args)


def _importing(frame) -> bool:
    """Whether the main thread is inside an ``import``. An exception raised there can land in an
    extension module's initialisation (NumPy, jaxlib): NumPy turns it into an ``ImportError``,
    jaxlib's nanobind code into ``std::terminate`` (exit -6), and a half-initialised module has
    also ended in a segfault: so the signal waits until the import is done."""
    depth = 0
    while frame is not None and depth < 500:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame, depth = frame.f_back, depth + 1
    return False


def flush_std() -> None:
    """Flush stdout and stderr (before ``os._exit``)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
