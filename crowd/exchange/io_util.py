"""Writing outputs without ever leaving a half-written file behind: `atomic_write_bytes`,
`atomic_write_text`, and `make_folder` for the folders they go in."""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from ..errors import CrowdError

TEXT_INPUT_BYTES = 64 << 20  # a scene, targets or roles file larger than this is refused


def read_regular(path: str | Path, limit: int, fail, longer_ok: bool = False) -> bytes:
    """At most `limit` bytes of a regular file (a longer one refused, or with `longer_ok` cut
    to them); fail(why) -> an exception to raise for anything else (a FIFO would block,
    /dev/zero never ends, and neither reports a size to check first)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise fail(f"cannot be opened ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise fail("is not a regular file")
        # A regular file's size is known: read that much (and one byte more, should it have
        # grown), not a buffer of `limit` bytes.
        data = fh.read(min(st.st_size, limit) + 1)
    if len(data) > limit:
        if longer_ok:
            return data[:limit]
        raise fail(f"over {limit} bytes; larger files are refused")
    return data


def read_text_input(path: str | Path, fail, limit: int = TEXT_INPUT_BYTES) -> str:
    """A user's text file (scene, targets, roles) as UTF-8, read as `read_regular` reads."""
    data = read_regular(path, limit, fail)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise fail(f"is not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write data to a temporary file beside path, then rename it over path.

    A reader sees the old file or the new one, never a partial one; a crash leaves at most a
    stray temporary file, never a truncated output. A file replaced keeps its mode.
    """
    path = Path(path)
    make_folder(path.parent, path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates the file 0600; give the output the mode the file it replaces had,
        # else the permissions a plain open() would.
        try:
            mode = stat.S_IMODE(os.stat(path).st_mode)
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def check_output_path(path: str | Path) -> Path:
    """Before the work: CrowdError when `path` cannot be written because a part of the way
    to it is a file (creates nothing)."""
    path = Path(path)
    for p in path.parents:
        if p.exists():
            if not p.is_dir():
                raise CrowdError(f"{path}: cannot write there: {p} is a file, not a folder")
            break
    return path


def make_folder(folder: str | Path, for_path: str | Path | None = None) -> Path:
    """Create `folder` (and its parents) if missing; CrowdError naming the output when a part
    of the way is a file, not a folder."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocked = next((p for p in [folder, *folder.parents] if p.exists() and not p.is_dir()),
                       folder)
        raise CrowdError(f"{for_path or folder}: cannot write there: {blocked} is a file, not "
                         "a folder") from None
    return folder


def atomic_write_text(path: str | Path, text: str) -> Path:
    """atomic_write_bytes for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))
