"""What signals do in usfnav's processes.

- SIGTERM and SIGINT (Ctrl-C) end a learner or an actor cleanly: `stop_on_sigterm_and_sigint`.
- In a command that starts child processes (`launch`, `dashboard`) they raise KeyboardInterrupt, so that it
  stops its children instead of leaving them running: `interrupt_on_sigterm_and_sigint`.
- STACKS_SIGNAL (`kill -USR1 PID`) prints the stacks of a learner's or an actor's threads and goes on.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import threading
from collections.abc import Callable, Iterator

# `usfnav launch` sends it to a child that has not exited in time, before stopping it
STACKS_SIGNAL = signal.SIGUSR1


def stop_on_sigterm_and_sigint(stop: Callable[[str], None]) -> None:
    """From now on SIGTERM and SIGINT call `stop` with the signal's name, on a thread of its own. Not in
    the handler: Python runs a handler on the main thread between two of its bytecodes, which may be inside
    `Event.wait` on the very event `stop` sets, with the event's lock held, and `Event.set` would then wait
    for that lock forever. The handler only writes the signal's number to a pipe, which takes no lock."""
    read_end, write_end = os.pipe()

    def take_signals() -> None:
        while True:
            stop(signal.Signals(os.read(read_end, 1)[0]).name)

    def handler(signum, frame):
        os.write(write_end, bytes([signum]))

    threading.Thread(target=take_signals, name="stop-signals", daemon=True).start()
    for number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(number, handler)


@contextlib.contextmanager
def interrupt_on_sigterm_and_sigint() -> Iterator[None]:
    """Within it, SIGTERM, and SIGINT even where a shell started the process with it ignored (a background
    job), raise KeyboardInterrupt as Ctrl-C does, so that a command that started child processes (the
    launcher's learner and actors, the dashboard's viewer) stops them instead of leaving them running."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():  # handlers can only be set there
        yield
        return
    previous = {number: signal.signal(number, interrupt) for number in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def print_stacks_on_signal() -> None:
    """From now on STACKS_SIGNAL prints every thread's stack to stderr instead of ending the process: what a
    user sends a process that hangs, to see where."""
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
