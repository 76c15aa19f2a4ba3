"""The one exception type that means "the user's input is wrong" (the CLI maps it to exit 2)."""


class InputError(ValueError):
    """Bad input: the message is one line that names the problem and what to do about it."""
