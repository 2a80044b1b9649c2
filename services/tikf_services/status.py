"""A status line that says what is being waited for, once: on a terminal it is rewritten in place (``\\r`` and clear
to the end of the line), elsewhere (a log, a pipe) a line is printed only when the status changes."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping

# what the patient-estimator logs while numba compiles its kernels (or loads them from its cache): 13 s on a fresh
# install, before it declares its liveliness token
COMPILING = "compiling its kernels"
CLEAR = "\r\x1b[K"  # back to the start of the line, clear to its end


def waiting_for(missing: Iterable[str], notes: Mapping[str, str] | None = None) -> str:
    """``"patient-estimator (compiling its kernels), surgeon-console"``: the services still starting, in the order
    given, each with what is known of it."""
    notes = notes or {}
    return ", ".join(f"{s} ({notes[s]})" if notes.get(s) else s for s in missing)


def services_line(alive: Mapping[str, bool], seen: Iterable[str] = ()) -> str:
    """Where the expected services stand, for a monitor waiting for a trial: those that never came are starting,
    those that came and went are down."""
    seen = set(seen)
    starting = [s for s, up in alive.items() if not up and s not in seen]
    down = [s for s, up in alive.items() if not up and s in seen]
    ready = f"{sum(alive.values())}/{len(alive)} ready"
    if not starting and not down:
        return f"all {len(alive)} services ready; waiting for a trial"
    parts = [f"waiting for {waiting_for(starting)}"] if starting else []
    return "; ".join([*parts, *([f"down: {', '.join(down)}"] if down else []), ready])


class StatusLine:
    """One line of status on ``stream`` (default stderr): :meth:`show` rewrites it in place on a terminal and
    prints it as a new line elsewhere, in both cases only when it changed; :meth:`end` closes it."""

    def __init__(self, stream=None, tty: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.last: str | None = None

    def show(self, line: str) -> bool:
        """Show ``line``; False (nothing written) when it is the one already shown."""
        if line == self.last:
            return False
        self.last = line
        self.stream.write(CLEAR + line if self.tty else line + "\n")
        self.stream.flush()
        return True

    def end(self, line: str | None = None) -> None:
        """Replace the status with ``line`` as an ordinary line (None: just end it); the next :meth:`show` starts
        a new status."""
        if line is not None:
            self.stream.write((CLEAR if self.tty else "") + line + "\n")
        elif self.tty and self.last is not None:
            self.stream.write("\n")
        self.stream.flush()
        self.last = None
