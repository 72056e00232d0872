"""Why an input was not ingested."""

from __future__ import annotations

from dataclasses import dataclass


class RejectedInput(Exception):
    """An input file or log that cannot be ingested; ``reason`` says why, for ``rejects``."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Reject:
    """One rejected input as recorded in the manifest."""

    path: str
    """The input file (relative to the ingested folder), or ``path#log_id`` for one log of many."""
    reason: str
    """A sentence a user can act on."""
