"""The one error type ``core`` raises for bad input or a stage that cannot run.

Callers (operators, the batch run) catch :class:`SinewError` and show ``str(err)``:
one line naming the object, the stage and the cause.
"""

import re

#: exit codes of the command line: a caller can tell a partial success from a crash
EXIT_OK = 0
EXIT_OBJECTS_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130  # what shells report for Ctrl-C
EXIT_OUTPUT_CLOSED = 141  # what shells report for a process that wrote to a closed pipe (``| head``)

_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def one_line(text: object, limit: int = 500) -> str:
    """``text`` with control characters (newlines, escapes) shown as ``\\n``, ``\\x1b``, ...,
    shortened to ``limit`` characters: what reaches a log line always stays one line."""
    text = _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), str(text))
    return text if len(text) <= limit else text[: limit - 3] + "..."


class SinewError(Exception):
    """A clear, user-facing failure of one stage on one object."""

    def __init__(self, message, *, obj=None, stage=None):
        self.message = message
        self.obj = obj
        self.stage = stage
        super().__init__(message)

    def with_context(self, *, obj: str | None = None, stage: str | None = None) -> "SinewError":
        """Return the same error with the object / stage filled in where missing."""
        return SinewError(self.message, obj=self.obj or obj, stage=self.stage or stage)

    def __str__(self):
        where = ", ".join(
            p
            for p in (self.obj and f"object {one_line(repr(self.obj), 120)}", self.stage and f"stage {self.stage}")
            if p
        )
        return one_line(f"{where}: {self.message}" if where else self.message, 2000)
