"""SIGTERM and Ctrl-C end a learner's or an actor's run however the signal lands (common/signals.py)."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

from tests.service import safety

# The main thread polls the stop event as fast as it can, as a learner's monitor and an actor's waits do,
# so the signal lands inside Event.wait with the event's lock held more often than not. A handler that
# set the event itself hung there in about 6 of 10 such processes.
STOPPED_BY_A_SIGNAL = textwrap.dedent(
    """
    import threading
    from common.signals import stop_on_sigterm_and_sigint

    stop = threading.Event()
    stop_on_sigterm_and_sigint(lambda name: (print(name, flush=True), stop.set()))
    print("ready", flush=True)
    while not stop.wait(0):
        pass
    """
)


def test_sigterm_or_ctrl_c_always_stops_a_process_whose_main_thread_waits_on_the_stop_event():
    for attempt in range(12):
        number = signal.SIGINT if attempt % 2 else signal.SIGTERM
        process = subprocess.Popen([sys.executable, "-c", STOPPED_BY_A_SIGNAL], stdout=subprocess.PIPE, text=True)
        try:
            assert process.stdout.readline() == "ready\n"
            process.send_signal(number)
            out, _ = process.communicate(timeout=safety(1))
            assert process.returncode == 0 and out == f"{number.name}\n", (attempt, out)
        finally:
            process.kill()
            process.wait()
