"""What the command-line tests check again and again: a user's mistake ends in one line on stderr and exit
status 2, and a disk that fills up while a file is written."""
import errno
import os


def assert_one_line_2(stderr, rc: int, *needles) -> str:
    """stderr -- a string, or pytest's ``capsys`` read now, after the call that gave ``rc`` -- is one line
    without a traceback holding every needle, and ``rc`` is 2."""
    err = (stderr if isinstance(stderr, str) else stderr.readouterr().err).strip()
    assert rc == 2, err
    assert "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def fill_disk(monkeypatch, written_fraction: float = 0.0) -> None:
    """Every file written through ``os.fdopen`` (``mvpvnet.io.files.atomic_write_bytes``) fails with ENOSPC,
    after ``written_fraction`` of its data reached the disk."""
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: int(len(data) * written_fraction)])
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fdopen", lambda fd, mode="r": Full(real_fdopen(fd, mode)))
