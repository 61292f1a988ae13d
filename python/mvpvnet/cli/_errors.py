"""The one error path of the command-line tools: a user's mistake is one line on stderr and exit
status 2; a bug keeps its traceback. ``--debug`` shows the traceback of user errors too."""
from __future__ import annotations

import re
import sys

# what a user can cause: a bad config, argument or file, a damaged dataset or checkpoint, a full disk
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
                                                IsADirectoryError, PermissionError, OSError)


def _user_errors() -> tuple[type[BaseException], ...]:
    extra = []
    try:
        from ..data.tod_labels import SampleError
        extra.append(SampleError)
    except ImportError:  # pragma: no cover - the dataset reader's dependencies are missing
        pass
    return USER_ERRORS + tuple(extra)


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when the message is empty)."""
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.strerror:  # without the "[Errno 28]" of str(exc)
        text = exc.strerror if exc.filename is None else f"{exc.filename}: {exc.strerror}"
    return text.splitlines()[0] if text else type(exc).__name__


def printable(text) -> str:
    """``text`` (a path) safe to print on any terminal: bytes of a non-UTF-8 file name (Python's surrogate
    escapes) shown as \\udcXX instead of failing the print."""
    return str(text).encode("utf-8", "backslashreplace").decode("utf-8")


def as_flags(text: str, flags: dict[str, str]) -> str:
    """A library message in the words of a command line: the parameter it starts with (``checkpoint:``,
    ``mode 'stereo':``) and keyword hints (``overwrite=True``, ``mode='mono'``) become the tool's flags
    (``flags``: parameter name -> flag)."""
    def flag(name, value=None):
        f = flags.get(name)
        if f is None:
            return None
        return f if value in (None, "True") else f"{f} {value}"

    m = re.match(r"(\w+)(?: '([\w-]+)')?(?=:)", text)
    if m and flag(m.group(1), m.group(2)):
        text = flag(m.group(1), m.group(2)) + text[m.end():]
    return re.sub(r"\b(\w+)=(?:'([\w-]+)'|(True))", lambda k: flag(k.group(1), k.group(2) or k.group(3)) or k.group(0),
                  text)


def report(prog: str, exc: BaseException, flags: dict[str, str] | None = None) -> int:
    print(f"{prog}: {printable(as_flags(one_line(exc), flags or {}))}", file=sys.stderr)
    return 2


def run(prog: str, fn, debug: bool, flags: dict[str, str] | None = None) -> int:
    """``fn()`` -> its exit status; a user error -> one line on stderr and 2 (re-raised with ``debug``).
    ``flags`` (parameter name -> flag) puts the library's messages in the tool's words (:func:`as_flags`)."""
    try:
        return fn()
    except _user_errors() as exc:
        if debug:
            raise
        return report(prog, exc, flags)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
