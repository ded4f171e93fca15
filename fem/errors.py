"""The error types of user mistakes: one base for the whole project, one subclass per package.

:class:`GripforgeError` is what the command line catches and prints in one line;
each layer raises its own subclass (:class:`FemError` here,
``surrogate.errors.SurrogateError``, ``loop.errors.LoopError``), so a caller can
tell where a mistake was found. The base lives in the lowest layer, which every
other layer may import.
"""


class GripforgeError(ValueError):
    """A mistake a user can make (a config key, a file, a path, a setting).

    The message names the offending field and how to fix it.
    """


class FemError(GripforgeError):
    """Bad input to the finite-element layer: a scene, a design, a setting.

    The message names the offending field and how to fix it.
    """
