"""The one exception type sphtau raises for bad input."""


class InputError(ValueError):
    """Bad input: the message names the offending argument and, for arrays, the first bad index."""
