"""What SIGTERM and SIGINT do in the commands that start child processes."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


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
