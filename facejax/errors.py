"""The one exception type the CLI turns into a one-line message and a non-zero exit."""


class FacejaxError(Exception):
    """A user-facing error: bad input, an unstable configuration, a failed solve.

    The message is one line that names the file, key or value and says what was expected.
    """
