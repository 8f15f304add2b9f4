"""Files written atomically (a temp file in the same folder, then ``os.replace``) with the usual mode.

Torch-free on purpose: the replay's writer process imports it.
"""

from __future__ import annotations

import io
import os
import tempfile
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
