"""The project's error type: a one-line message for the user, never a traceback."""


class EpvaError(ValueError):
    """Bad input or a failed solve, with a message that names what and where.

    The CLI prints ``epvajax: error: <message>`` and exits with status 2.
    """
