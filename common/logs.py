"""Where the project's log lines go: every role logs to `logging.getLogger("usfnav.<role>")`, and the
process's entry point (the `usfnav` command, or a process that `launch` or `report` spawned) installs the
one handler here, which writes each line to standard output as it comes. And how a value or an error that
came from outside (a message, a file) is put into a line: short, one line, never with plain repr().

A leaf module: it imports nothing of the project.
"""

from __future__ import annotations

import contextlib
import logging
import reprlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = "usfnav"
REASON_CHARS = 200  # a reason is logged and kept in the status: it must not carry a sender's megabytes

# A list nested a thousand deep made repr() raise RecursionError, and an 8 MB string made an 8 MB reason.
_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother, _SHORT.maxlong, _SHORT.maxlist, _SHORT.maxdict = 2, 40, 40, 40, 4, 4


def shown(value: Any) -> str:
    """A short, safe rendering of a value that someone else chose."""
    try:
        return _SHORT.repr(value)
    except Exception:  # reprlib falls back on the type's own __repr__; received values are plain types
        return f"<a {type(value).__name__}>"


def one_line(text: str, limit: int = REASON_CHARS) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def reason(error: BaseException) -> str:
    """Why something failed, in one bounded line. A ValueError's text is the project's own reason (a
    ProtocolError, a bad file); any other error is named by its type, as it is not one we raised."""
    return one_line(str(error) if isinstance(error, ValueError) else f"{type(error).__name__}: {error}")


class _LineHandler(logging.StreamHandler):
    """The handler `configure_logging` installs (told apart from any other on the logger)."""


def configure_logging(prefix: str = "", level: int = logging.INFO) -> None:
    """Send `usfnav.*` records at `level` and above to stdout, one line each, after `prefix`. Calling it
    again replaces the prefix and level, never adds a second handler."""
    logger = logging.getLogger(ROOT)
    handler = next((h for h in logger.handlers if isinstance(h, _LineHandler)), None)
    if handler is None:
        handler = _LineHandler(sys.stdout)
        logger.addHandler(handler)
    handler.setFormatter(logging.Formatter(prefix.replace("%", "%%") + "%(message)s"))
    logger.setLevel(level)
    logger.propagate = False  # the lines are the program's output, not records for the root logger


class _ConsoleLogHandler(logging.FileHandler):
    """The handler `console_log` installs, one per file."""


@contextlib.contextmanager
def console_log(path: str | Path) -> Iterator[None]:
    """While it lasts, every `usfnav.*` line also goes to the end of `path`, stamped with its UTC time: the
    run folder keeps what the console showed."""
    logger = logging.getLogger(ROOT)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    handler = _ConsoleLogHandler(Path(path), encoding="utf-8")
    formatter = logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%dT%H:%M:%SZ")
    formatter.converter = time.gmtime
    handler.setFormatter(formatter)
    logger.addHandler(handler)
    logger.setLevel(min(logger.level or logging.INFO, logging.INFO))
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()
