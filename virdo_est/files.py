"""Files written atomically (a temp file in the same folder, then ``os.replace``) with the usual mode.

:func:`atomic_write` for bytes in memory, :func:`atomic_path` for writers that need a path of their own (a log
library that opens the file itself, or writes a folder). Torch-free on purpose: the replay's writer process
imports it.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def atomic_write(path: str | os.PathLike[str], blob: bytes | str) -> Path:
    """Write ``blob`` (str as UTF-8) to ``path`` atomically: a temp file in the same folder, fsync, then
    ``os.replace``; the file gets the usual mode (0o666 minus the umask). Returns the path."""
    path = Path(path)
    data = blob.encode("utf-8") if isinstance(blob, str) else blob
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path to write ``path`` through: ``<folder>/.<name>.<random>.partial/<name>`` (a new hidden folder
    beside ``path``, so the writer sees the final name and the rename stays on one file system).

    What the block writes there — a file or a folder (a rosbag2 bag) — is renamed onto ``path`` when the block exits
    without an exception (a file fsynced first; a folder replaces an existing folder at ``path``); on an exception
    it is removed and nothing appears at ``path``. The parent folders are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    tmp = tmpdir / path.name
    try:
        yield tmp
        if tmp.is_file():
            with tmp.open("rb") as fh:
                os.fsync(fh.fileno())
        elif not tmp.is_dir():
            raise FileNotFoundError(f"{path}: nothing was written to its temporary path {tmp}")
        elif path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def default_file_mode() -> int:
    """0o666 minus the process umask (read by setting and restoring it): the mode ``open`` would give a new
    file, for files first written under a ``mkstemp`` name (0o600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_figure(fig: Any, path: str | os.PathLike[str], *, dpi: int = 100) -> Path:
    """Render a matplotlib figure to PNG, close it, and write it with :func:`atomic_write`. Returns the path."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return atomic_write(path, buf.getvalue())
