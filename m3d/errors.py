"""Errors that reach the user as one line and an exit code.

`InputError` (exit 2) is for anything the user can fix by changing what they pass: a bad option
value, a file that is not a checkpoint, a checkpoint of the wrong kind. `M3dError` (exit 1) is a
runtime failure of a correct request. Messages say what is wrong, where, and what to do.
"""


def quoted(text: str, limit: int = 80) -> str:
    """`text` quoted for a one-line message (as `repr` does), cut after `limit` characters with
    an ellipsis: a 100,000-character prompt does not make a 200 KB error line."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + "…"


def quoted_words(words: list[str], limit: int = 5) -> str:
    """The first `limit` of `words`, each quoted (and cut) for a one-line message, and how many
    more there are."""
    shown = ", ".join(quoted(w, 20) for w in words[:limit])
    return shown + (f" and {len(words) - limit} more" if len(words) > limit else "")


class M3dError(Exception):
    """A runtime failure, reported as one line; exit code 1."""

    exit_code = 1


class CollapsedError(M3dError):
    """A stage's field ended collapsed (empty, or filling its bound): a runtime failure that
    names the collapse and what to try; nothing is written."""


class ReaderGone(M3dError):
    """stdout was closed by its reader (a pipe into `head`): exit code 141, as for a process
    killed by SIGPIPE, and nothing is printed."""

    exit_code = 141


class InputError(M3dError):
    """Bad input or usage that the user can correct; exit code 2."""

    exit_code = 2


class CheckpointError(InputError):
    """A file or stream that is not a valid checkpoint for the request; exit code 2."""


class NotACheckpointError(CheckpointError):
    """Input that is no m3d checkpoint at all (another kind of file), as opposed to a damaged
    one; a command that also reads other files can say what else it expected."""


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that `finally` blocks and atomic writes clean up.

    Like KeyboardInterrupt it is not an Exception: a run's loop saves its state on either one
    and lets it through."""
