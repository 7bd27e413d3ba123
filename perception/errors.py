"""Domain errors of the library: what callers (the HTTP service, the CLI, the ROS node, batch
tools) map to their own error shapes. None of them knows about HTTP.

* ``InputError(field, reason)``: the caller's input is wrong (a broken image, a goal outside
  the grid, a goal inside an observed wall). ``field`` names the input at fault (the service's
  form field, a CLI option's name, a ROS topic role) or is None when no single input is.
* ``UnsupportedInput``: an ``InputError`` for a recognisable but unsupported format (a GIF
  where a PNG/JPEG belongs).
* ``ModelUnavailable(field, reason)``: the request needs a model this process did not load
  (the input is fine; another configuration would serve it).
* ``DeadlineExceeded``: the caller's deadline passed before a stage could start.

``InputError`` is a ``ValueError``, so code that catches ``ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["InputError", "UnsupportedInput", "ModelUnavailable", "DeadlineExceeded"]


class InputError(ValueError):
    """Input the pipeline refuses: ``field`` at fault (or None) and a reason a person can act
    on."""

    def __init__(self, field: str | None, reason: str) -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.field = field
        self.reason = reason


class UnsupportedInput(InputError):
    """A known format the pipeline does not read (e.g. GIF, WebP where PNG/JPEG belongs)."""


class ModelUnavailable(RuntimeError):
    """The input needs a model that is not loaded: ``field`` is the input that needs it."""

    def __init__(self, field: str | None, reason: str) -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.field = field
        self.reason = reason


class DeadlineExceeded(TimeoutError):
    """The caller's deadline passed before a stage could start; the work was abandoned."""
