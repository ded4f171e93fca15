"""The one exception type of :mod:`loop` for mistakes a user can make."""

from fem.errors import GripforgeError


class LoopError(GripforgeError):
    """Bad input to the loop layer: a genome, a campaign setting, a log file.

    The message names the offending field and how to fix it.
    """
