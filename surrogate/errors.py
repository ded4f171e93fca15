"""The one exception type of :mod:`surrogate` for mistakes a user can make."""

from fem.errors import GripforgeError


class SurrogateError(GripforgeError):
    """Bad input to the surrogate layer: a grasp log, a design archive, a model setting, a registry path.

    The message names the offending file, column or field and how to fix it;
    the command line prints it in one line.
    """
