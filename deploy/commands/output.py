"""What the commands print: a live status line on a terminal, JSON, matrices."""

from __future__ import annotations

import json
import sys
import time

import numpy as np


class LiveLine:
    """A single status line on a terminal's stderr, shown only once a command has run for a second."""

    def __init__(self, enabled: bool, delay_s: float = 1.0) -> None:
        self.enabled = enabled
        self.start = time.monotonic()
        self.delay_s = delay_s
        self.last = 0.0
        self.shown = False

    def update(self, text: str) -> None:
        now = time.monotonic()
        if not self.enabled or now - self.start < self.delay_s or now - self.last < 0.1:
            return
        self.last = now
        self.shown = True
        sys.stderr.write(f"\r\033[K{text}")
        sys.stderr.flush()

    def close(self) -> None:
        """Clear the line; calling it again does nothing."""
        if self.shown:
            self.shown = False
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


def print_json(obj: object) -> None:
    """--json: one JSON document and nothing else on stdout."""
    json.dump(obj, sys.stdout)
    sys.stdout.write("\n")


def format_matrix(M: np.ndarray, indent: str = "    ") -> str:
    return "\n".join(indent + " ".join(f"{x:+.6f}" for x in row) for row in M)
