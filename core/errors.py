"""The one error type ``core`` raises for bad input or a stage that cannot run.

Callers (operators, the batch run) catch :class:`SinewError` and show ``str(err)``:
one line naming the object, the stage and the cause.
"""


class SinewError(Exception):
    """A clear, user-facing failure of one stage on one object."""

    def __init__(self, message, *, obj=None, stage=None):
        self.message = message
        self.obj = obj
        self.stage = stage
        super().__init__(message)

    def with_context(self, *, obj=None, stage=None):
        """Return the same error with the object / stage filled in where missing."""
        return SinewError(self.message, obj=self.obj or obj, stage=self.stage or stage)

    def __str__(self):
        where = ", ".join(p for p in (self.obj and f"object {self.obj!r}",
                                      self.stage and f"stage {self.stage}") if p)
        return f"{where}: {self.message}" if where else self.message
