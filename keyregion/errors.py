"""The one exception type that means "the user's input is wrong" (the CLI maps it to exit 2)."""

from .text import printable


class InputError(ValueError):
    """Bad input: the message is one line that names the problem and what to do about it.

    Messages quote the input (file names, keys, values) and are printed on terminals, so their
    control characters are escaped here, once for every message (`text.printable`).
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(printable(message))
