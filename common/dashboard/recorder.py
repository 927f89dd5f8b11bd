"""The run's telemetry: one rerun recording shared by the learner and every actor, and metrics.jsonl.

Callers never wait on logging. Each call puts one event on a bounded queue (a full queue drops the event
and counts it) and a single background thread does the rerun calls and the file writes. That thread
matters for three reasons: rerun timelines are per thread, so every event carries its own times and the
logging thread sets them before each call; a rerun sink that cannot reach its server makes each log call
take about 300 us instead of 40 (measured here), which the training loop must not pay; and building images
reads the scene file, which is slow.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr

APP_ID = "usfnav"
QUEUE_EVENTS = 20_000
CLOSE_SECONDS = 3.0
Times = dict[str, float | int]  # "frames", "version", "step": sequence timelines; "wall": seconds since the epoch
# An archetype, a list of them, or a callable returning either (or a list of (entity, archetype) pairs).
# Callables run in the logging thread: building archetypes costs tens of microseconds of Python each.
Archetypes = Any


class Recorder:
    """Non-blocking logging to an optional rerun stream and an optional JSONL file."""

    def __init__(self, stream: rr.RecordingStream | None = None, jsonl: Path | None = None):
        self.stream = stream
        self.jsonl = open(jsonl, "a", buffering=1 << 16) if jsonl is not None else None
        self.events: queue.Queue = queue.Queue(QUEUE_EVENTS)
        self.dropped = 0
        self.errors: list[str] = []
        self.closed = False
        self.thread = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self.thread.start()

    # --- what callers use: each returns at once --------------------------------------------------
    def log(self, entity: str, archetypes: Archetypes, times: Times | None = None, static: bool = False) -> None:
        """An entity's data in the rerun recording (nothing when there is no stream)."""
        if self.stream is not None:
            self._put(("log", entity, archetypes, times, static))

    def row(self, record: dict) -> None:
        """One line of metrics.jsonl (nothing when there is no file)."""
        self.rows([record])

    def rows(self, records: list[dict]) -> None:
        if self.jsonl is not None and records:
            self._put(("rows", records))

    def columns(self, entity: str, times: dict[str, list], values: list[float]) -> None:
        """Many scalar rows of one entity in one call (rerun's send_columns): far cheaper than a log
        call per row, for per-episode curves when hundreds of episodes end each second."""
        if self.stream is not None and values:
            self._put(("columns", entity, times, values))

    def scalars(self, prefix: str, values: dict[str, float | None], times: Times, kind: str) -> None:
        """Each value as a rerun series `prefix/name`, and all of them as one JSONL row of this kind."""
        present = {k: float(v) for k, v in values.items() if v is not None}
        self.log(prefix, lambda: [(f"{prefix}/{name}", rr.Scalars(v)) for name, v in present.items()], times)
        self.row({"kind": kind, **times, **present})

    def call(self, function: Callable[[rr.RecordingStream], None]) -> None:
        """Run `function(stream)` in the logging thread, such as sending a blueprint."""
        if self.stream is not None:
            self._put(("call", function))

    def problems(self) -> str | None:
        """What went wrong while logging, in one line, or None."""
        parts = ([f"{self.dropped:,} events dropped (queue full)"] if self.dropped else []) + (
            ["errors: " + "; ".join(self.errors)] if self.errors else []
        )
        return ", ".join(parts) or None

    def _put(self, event: tuple) -> None:
        if self.closed:
            return
        try:
            self.events.put_nowait(event)
        except queue.Full:
            self.dropped += 1

    # --- the logging thread ---------------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            event = self.events.get()
            if event is None:
                break
            try:
                self._handle(event)
            except Exception as exc:  # bad data in one event must not end the logging of a run
                self._note(exc)
            if self.jsonl is not None and self.events.empty():
                try:
                    self.jsonl.flush()
                except OSError as exc:  # a full disk: the lines stay buffered, and training goes on
                    self._note(exc)

    def _note(self, error: Exception) -> None:
        if len(self.errors) < 10:
            self.errors.append(f"{type(error).__name__}: {error}")

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "rows":
            self.jsonl.writelines(json.dumps(record) + "\n" for record in event[1])
            return
        if kind == "columns":
            _, entity, times, values = event
            indexes = [
                rr.TimeColumn(name, timestamp=v) if name == "wall" else rr.TimeColumn(name, sequence=v)
                for name, v in times.items()
            ]
            self.stream.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
            return
        if kind == "call":
            event[1](self.stream)
            return
        _, entity, archetypes, times, static = event
        stream = self.stream
        stream.reset_time()
        for name, value in (times or {}).items():
            if name == "wall":
                stream.set_time(name, timestamp=value)
            else:
                stream.set_time(name, sequence=int(value))
        if callable(archetypes):
            archetypes = archetypes()
        if isinstance(archetypes, list) and archetypes and isinstance(archetypes[0], tuple):
            for path, data in archetypes:  # several entities built by one callable
                stream.log(path, data, static=static)
        elif isinstance(archetypes, (list, tuple)):
            stream.log(entity, *archetypes, static=static)
        else:
            stream.log(entity, archetypes, static=static)

    def close(self, seconds: float = CLOSE_SECONDS) -> None:
        """Log what is queued (for at most `seconds`), then flush and close the sinks; later calls are ignored."""
        if self.closed:
            return
        self.closed = True
        deadline = time.monotonic() + seconds
        while self.thread.is_alive() and time.monotonic() < deadline:
            try:
                self.events.put(None, timeout=0.1)
                break
            except queue.Full:
                continue
        self.thread.join(max(0.0, deadline - time.monotonic()))
        if self.jsonl is not None and not self.thread.is_alive():
            try:
                self.jsonl.close()
            except OSError as exc:  # what a full disk kept buffered is lost; the run's end is not
                self._note(exc)
        if self.stream is not None:
            try:
                self.stream.flush(timeout_sec=max(0.5, deadline - time.monotonic()))
            except RuntimeError:
                pass  # a sink that cannot reach its server: its data is dropped, training is not held up
            self.stream.disconnect()
