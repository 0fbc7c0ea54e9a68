"""How the optimiser talks to whoever runs it (the add-on's jobs, the CLI's progress bar).

``diffhead generate --progress json`` prints one JSON object a line on stdout; each has an
``"event"``:

- ``progress``: ``iteration``, ``total``, ``phase``, ``losses`` (name -> float), ``it_per_s``,
  ``eta_s``, ``preview`` (a PNG path or null), ``device`` (the torch device the run uses, e.g.
  ``cpu``, ``cuda:0``) and the stability counts (``rollbacks``, ``guidance_nonfinite``,
  ``mask_fallbacks``, ``mask_background_rejections``);
- ``note``: ``message``, something the user should know (a fallback, a resume, a cleaned leftover);
- ``stage``: ``message``, a step outside the iterations that takes seconds (loading a model,
  preparing the template, a mask refresh, the bake), said as it starts;
- ``rollback``: ``iteration``, ``lr_scale``: a non-finite step was undone;
- ``done``: ``iteration``, ``total``, ``bundle`` (the bundle folder written), ``device``.

``diffhead track --progress json`` prints ``progress`` events (``phase`` ``detect``: frames
read, then ``fit``: the fit's steps; ``iteration``, ``total``, ``it_per_s``, ``eta_s``) and
a ``done`` event with ``sequence`` (the ``.npz`` written), ``frames`` and ``tracked``.

``diffhead batch --progress json`` prints, while an avatar runs, its ``avatar_progress`` events
(``prompt``, ``seed``, ``folder``, ``iteration``, ``total``, ``eta_s``, ``device``: its own
optimiser's progress, at most one a second per avatar), per avatar finished an ``avatar`` event
(``prompt``, ``seed``, ``folder``, ``status``, ``attempts``, ``seconds``, ``error``) and then a
``batch`` event (``finished``, ``total``, ``done``, ``failed``, ``eta_s``); with ``--engine ray``
also a ``pending`` event (``message``, ``waiting``, ``seconds``, ``demand``, ``available``) when
avatars waited that long for Ray resources with none running, and a ``stopping`` event
(``message``, ``running``) when a signal stops the batch.

Errors go to stderr as one line starting with :data:`ERROR_PREFIX`; the exit code says how
the run ended (:data:`EXIT_OK` ... :data:`EXIT_INTERRUPTED`). A child ended by SIGTERM before
its handler was installed shows as ``-15`` (``subprocess``) or ``143`` (a shell): both are
a cancel too (:data:`CANCELLED_RETURNCODES`). Standard library only.
"""

from __future__ import annotations

import json

from .jsontext import loads as json_loads

__all__ = [
    "PROGRESS",
    "NOTE",
    "STAGE",
    "ROLLBACK",
    "DONE",
    "AVATAR",
    "AVATAR_PROGRESS",
    "BATCH",
    "PENDING",
    "STOPPING",
    "ERROR_PREFIX",
    "EXIT_OK",
    "EXIT_FAILED",
    "EXIT_USAGE",
    "EXIT_INTERRUPTED",
    "CANCELLED_RETURNCODES",
    "event_line",
    "parse_event_line",
    "error_line",
    "duration_text",
]

PROGRESS, NOTE, ROLLBACK, DONE = "progress", "note", "rollback", "done"
STAGE = "stage"
AVATAR, AVATAR_PROGRESS, BATCH, PENDING, STOPPING = (
    "avatar",
    "avatar_progress",
    "batch",
    "pending",
    "stopping",
)

ERROR_PREFIX = "diffhead: error:"

EXIT_OK = 0
#: the optimisation itself failed (non-finite values after every rollback, a failed step)
EXIT_FAILED = 1
#: bad input: a file, a setting or an output that is refused; the message names it
EXIT_USAGE = 2
#: stopped by SIGINT / SIGTERM after checkpointing: ``--resume`` continues
EXIT_INTERRUPTED = 130
CANCELLED_RETURNCODES = (EXIT_INTERRUPTED, -15, 143)


def event_line(event: dict) -> str:
    """One event as its JSON line (numbers such as numpy floats written as floats)."""
    return json.dumps(event, default=float)


def parse_event_line(line: str) -> dict | None:
    """The event on a line of the child's stdout, or None for anything else (a library's
    print, a partial line)."""
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        event = json_loads(line)
    except json.JSONDecodeError:
        return None
    return event if isinstance(event, dict) and "event" in event else None


def error_line(message: str) -> str:
    """The stderr line of an error (``diffhead: error: ...``)."""
    return f"{ERROR_PREFIX} {message}"


def duration_text(seconds) -> str:
    """An event's ``eta_s`` (or any seconds) for a person: ``"45 s"``, ``"12 min"``, ``"3.5 h"``;
    ``"?"`` when unknown (None, NaN, negative)."""
    try:
        seconds = float(seconds)
    except (TypeError, ValueError):
        return "?"
    if not seconds == seconds or seconds < 0 or seconds == float("inf"):
        return "?"
    return (
        f"{seconds:.0f} s"
        if seconds < 90
        else f"{seconds / 60:.0f} min"
        if seconds < 5400
        else f"{seconds / 3600:.1f} h"
    )
