"""The one error path of the command-line tools: a user's mistake is one line on stderr and exit
status 2; a bug keeps its traceback. ``--debug`` shows the traceback of user errors too."""
from __future__ import annotations

import sys

# what a user can cause: a bad config, argument or file, a damaged dataset or checkpoint, a full disk
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
                                                IsADirectoryError, PermissionError, OSError)


def _user_errors() -> tuple[type[BaseException], ...]:
    extra = []
    try:
        from ..data.tod import SampleError
        extra.append(SampleError)
    except ImportError:  # pragma: no cover - the dataset reader's dependencies are missing
        pass
    return USER_ERRORS + tuple(extra)


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when the message is empty)."""
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    return text.splitlines()[0] if text else type(exc).__name__


def report(prog: str, exc: BaseException) -> int:
    print(f"{prog}: {one_line(exc)}", file=sys.stderr)
    return 2


def run(prog: str, fn, debug: bool) -> int:
    """``fn()`` -> its exit status; a user error -> one line on stderr and 2 (re-raised with ``debug``)."""
    try:
        return fn()
    except _user_errors() as exc:
        if debug:
            raise
        return report(prog, exc)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
