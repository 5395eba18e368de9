"""User-facing errors.

Every error caused by the user's input (a missing file, a malformed line, a wrong option) is a
:class:`HandbenchError` whose message is one line naming the file, the line or frame, and what to
do. The CLI prints it as ``error: <message>`` and exits with status 2, never with a traceback.
"""

#: Characters of user-supplied text (a frame name, a token) a message quotes at most: a hostile
#: file must not turn one error line into megabytes.
QUOTE_CHARS = 80


def quote(text) -> str:
    """``repr(text)``, cut to :data:`QUOTE_CHARS` characters with the full length said."""
    text = str(text)
    if len(text) <= QUOTE_CHARS:
        return repr(text)
    return f"{text[:QUOTE_CHARS]!r}... ({len(text)} characters)"


class HandbenchError(Exception):
    """An error in the user's input or environment, with a one-line, actionable message."""

    exit_code = 2


class InputFormatError(HandbenchError):
    """A file whose content does not follow its documented format.

    Args:
        path: the offending file.
        message: what is wrong and what was expected.
        line: 1-based line number, when the format is line-based.
        frame: the frame id, when the problem is tied to one frame.
    """

    def __init__(self, path, message, *, line=None, frame=None):
        self.path = str(path)
        self.line = line
        self.frame = frame
        where = self.path
        if line is not None:
            where += f":{line}"
        if frame is not None:
            text = str(frame)
            # Quoted (escaped) unless short and printable: a name from a file must not send
            # the terminal control sequences.
            shown = text if len(text) <= QUOTE_CHARS and text.isprintable() else quote(text)
            where += f" (frame {shown})"
        super().__init__(f"{where}: {message}")
