"""Ctrl-C and SIGTERM. Every command takes a SIGTERM on its Ctrl-C path (``sigterm_as_interrupt``);
evaluation defers one while its worker pool starts (``interrupts_deferred``).

Ctrl-C in training: the first one stops the run after the step it is in and saves that
step; a second one stops at once. A SIGTERM (``kill``, ``timeout``, a job scheduler's notice)
counts as a Ctrl-C. Processes that serve the run ignore Ctrl-C.

Why not stop at once: a run saves last.pt every --save_every steps, so a bare KeyboardInterrupt
loses up to that many steps, and one that lands inside an optimiser update leaves weights that
no step count describes, which cannot be saved. The data workers are stopped by the trainer that
started them: left to the terminal's SIGINT, each printed its own traceback (or torch's "worker
killed by signal") after the trainer's one-line message.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import ExitStack, contextmanager
from types import SimpleNamespace


class StoppedAtStep(KeyboardInterrupt):
    """The run stopped on a Ctrl-C after step ``step``, which is saved in ``path``."""

    def __init__(self, step: int, path):
        super().__init__(f"stopped at step {step}")
        self.step, self.path = step, path


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# What a DDP launcher sends its processes to pass on a stop request it received: a request
# like the first Ctrl-C, never the second (after a terminal's Ctrl-C the processes have had
# their own SIGINT already, and the forwarded one must not stop them without saving).
FORWARDED_STOP = getattr(signal, "SIGUSR1", None)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()   # signals are set only there


class StopRequest:
    """Context manager: while inside, the first SIGINT or SIGTERM only sets ``requested`` (the
    loop checks it between steps); a second raises KeyboardInterrupt. FORWARDED_STOP (a DDP
    launcher's) only ever sets ``requested``. ``announce``: say so on stderr (one DDP process
    does). Outside the main thread, where no handler can be set, ``requested`` stays False and
    the signals work as usual."""

    def __init__(self, enabled: bool = True, announce: bool = True):
        self.enabled, self.announce, self.requested = enabled, announce, False
        self._direct = 0     # SIGINTs and SIGTERMs seen (a forwarded stop may come first)
        self._handlers = ExitStack()

    def __enter__(self) -> "StopRequest":
        if self.enabled:
            self._handlers.enter_context(signals_to(self._on_signal))
            if FORWARDED_STOP is not None:
                self._handlers.enter_context(signals_to(self._on_forwarded, (FORWARDED_STOP,)))
        return self

    def _on_signal(self, signum, frame) -> None:
        self._direct += 1
        if self._direct > 1:
            raise KeyboardInterrupt
        self._on_forwarded(signum, frame)

    def _on_forwarded(self, signum, frame) -> None:
        if self.requested:
            return
        self.requested = True
        if self.announce:
            sys.stderr.write("\ninterrupt: the run stops after this step and saves it "
                             "(Ctrl-C again stops now, without saving)\n")
            sys.stderr.flush()

    def __exit__(self, *exc) -> bool:
        self._handlers.close()
        return False


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


@contextmanager
def interrupts_deferred():
    """While inside, a SIGINT or SIGTERM only sets ``.requested`` on the object yielded; the
    caller acts on it after the block. For work that must not be cut in the middle: a
    KeyboardInterrupt while a Pool writes a spawned worker's start-up data to its pipe leaves
    the worker unpickling half of it, and it dies with a traceback of its own."""
    state = SimpleNamespace(requested=False)

    def note(signum, frame):
        state.requested = True
    with signals_to(note):
        yield state


@contextmanager
def signals_to(handler, signals: tuple[int, ...] = STOP_SIGNALS):
    """While inside, ``signals`` (SIGINT and SIGTERM) go to ``handler`` (a function of
    (signum, frame), or signal.SIG_IGN), in the main thread; elsewhere nothing changes. A
    signal the process was started ignoring (``cmd &`` in a script) stays ignored."""
    previous = {}
    if _main_thread():
        previous = {s: signal.signal(s, handler) for s in signals
                    if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def sigterm_as_interrupt() -> None:
    """Make SIGTERM a KeyboardInterrupt in this process: the script's Ctrl-C path then runs (a
    one-line message, temporaries removed) instead of a silent exit that leaves them behind.
    A SIGTERM the process was started ignoring stays ignored."""
    if _main_thread() and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        signal.signal(signal.SIGTERM, _raise_interrupt)


@contextmanager
def signals_ignored(*signals: int):
    """Processes started inside ignore ``signals`` (default SIGINT) from their first
    instruction: an ignored signal stays ignored across exec, and Python then sets no
    KeyboardInterrupt handler. Terminals send Ctrl-C, and ``timeout`` and job schedulers their
    SIGTERM, to the whole process group; the process that starts these stops them (a DataLoader
    or a Pool does, when it is closed). Only SIGINT for a Pool: it stops its workers by SIGTERM.
    """
    with signals_to(signal.SIG_IGN, signals or (signal.SIGINT,)):
        yield


PR_SET_PDEATHSIG = 1    # linux/prctl.h


def die_with_parent() -> None:
    """Have the kernel kill this process when the process that started it dies (Linux; a
    no-op elsewhere). For a worker that has left its trainer's process group: a trainer killed
    outright (kill -9, the OOM killer) can stop nothing, and the worker, blocked on a queue no
    one reads, stayed alive, orphaned, for minutes."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:      # it died before the request was in place
        os._exit(1)


def leave_process_group(*_ignored) -> None:
    """Move this process into a process group of its own, out of reach of signals sent to
    the trainer's group. For a DataLoader worker (a ``worker_init_fn``): torch sets its own
    SIGTERM handler in the worker (ending it unless the trainer sent the signal), which
    undoes an inherited ignore, and a worker ended that way makes torch raise in the trainer
    wherever it happens to be, in the middle of an optimiser step too."""
    os.setpgid(0, 0)
