"""The one exception type of :mod:`fem` for mistakes a user can make."""


class FemError(ValueError):
    """Bad input to the finite-element layer: a scene, a design, a setting.

    The message names the offending field and how to fix it.
    """
