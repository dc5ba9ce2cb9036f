"""What the command-line entry points share: bad input ends them with a one-line reason."""
from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator

from checkpoints_port.torch_reader import CheckpointError
from jaxnav.fileio import DirectoryBusy

# unreadable or missing files, bad checkpoints, scene specs and settings, a run dir in use
INPUT_ERRORS = (OSError, ValueError, CheckpointError, DirectoryBusy)
TRACEBACK_ENV = "JAXNAV_TRACEBACK"  # set to 1: input errors keep their traceback


@contextlib.contextmanager
def input_errors(what: str = "") -> Iterator[None]:
    """An input error raised inside ends the process: ``error: WHAT: reason (...)`` on one line, status 1."""
    try:
        yield
    except INPUT_ERRORS as e:
        if os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            raise
        reason = " ".join(str(e).split()) or type(e).__name__
        sys.exit(f"error: {what + ': ' if what else ''}{reason} ({TRACEBACK_ENV}=1 shows where)")
