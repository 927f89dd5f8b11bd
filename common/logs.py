"""Where the project's log lines go: every role logs to `logging.getLogger("usfnav.<role>")`, and the
process's entry point (the `usfnav` command, or a process that `launch` or `report` spawned) installs the
one handler here, which writes each line to standard output as it comes.

A leaf module: it imports nothing of the project.
"""

from __future__ import annotations

import logging
import sys

ROOT = "usfnav"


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
