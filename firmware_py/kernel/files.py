"""Files every part of the project reads or writes the same way.

``write_atomic``: crash-safe file replacement, the one way every file the robot rewrites is
written (parameters, signing timestamps, results): a temporary file in the same directory,
flushed and fsynced, renamed onto the path, then the directory fsynced so that the rename
itself survives a power loss. A crash leaves the old content or the new, never a torn file;
on any failure the temporary file is removed and the old file is untouched.

``read_key``: the fleet's 32-byte signing key, from a file holding it as 64 hexadecimal
characters (the robot's config and the base station read the same file)."""

from __future__ import annotations

import os
import itertools
import re
from pathlib import Path

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")
_TMP_NAMES = itertools.count()


class KeyFileError(ValueError):
    """A key file (or the signing-timestamp file kept beside it) that cannot be used; the
    message names the file."""


def read_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path``: ASCII, exactly 64 hexadecimal characters on one line,
    whitespace around them ignored. KeyFileError, naming the path, if the file cannot be
    read or holds anything else."""
    try:
        text = Path(path).read_text(encoding="ascii")
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the signing key: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: expected the signing key as 64 hex characters (32 bytes), "
                           f"found bytes that are not ASCII") from None
    except ValueError as exc:               # a path with a NUL byte
        raise KeyFileError(f"{str(path)!r}: not a usable path for the signing key: {exc}") from None
    text = text.strip()
    if not _HEX_KEY.fullmatch(text):
        raise KeyFileError(f"{path}: expected the signing key as 64 hex characters (32 bytes) on one line, "
                           f"found {len(text)} characters" + (" on several lines" if "\n" in text else ""))
    return bytes.fromhex(text)


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` can only set it, which
    another thread creating a file at that moment would see)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _create_temporary(path: Path) -> tuple[int, str]:
    """A new file beside ``path``, owner-only, that no one else has: ``mkstemp``'s contract
    without ``tempfile`` (which brings ``random`` and ``shutil``, and with it bz2 and lzma:
    1.4 MiB of a robot process's 48)."""
    for _ in range(100):
        tmp = str(path.parent / f".{path.name}.{os.getpid()}.{next(_TMP_NAMES)}.{os.urandom(3).hex()}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path.parent}: no free temporary name for {path.name}")


def write_atomic(path: str | os.PathLike[str], data: str | bytes, mode: int = 0o666) -> None:
    """``data`` at ``path`` as a new file (see the module docstring), with the permissions an
    ``open`` would give it (``mode`` less the umask: a report readable by the group under the
    unit's UMask=0027), not mkstemp's owner-only 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    fd, tmp = _create_temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode & ~_umask())
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
