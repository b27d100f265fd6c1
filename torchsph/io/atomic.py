"""The one way torchsph writes a file: checked against the output folder, then temporary file +
fsync + ``os.replace``.

Every writer of ``torchsph simulate`` and ``torchsph generate`` (frames, surfaces, renders,
checkpoints, summaries, shards, splits, metadata) goes through :func:`atomic_path`, so

* a crash, a kill or Ctrl-C at any point leaves either the old file or the complete new
  one, never a torn file (the temporary ``.<name>.<random>.tmp`` is removed on an
  exception, and made with ``O_EXCL``, so a link planted under its name is never followed);
* a write never follows a symbolic link out of the output folder: while
  :func:`output_root` is active (or ``root`` is passed), the target and every folder between
  the root and it are checked, and a link whose target lies outside the root raises
  :class:`~torchsph.errors.UnsafeOutput` naming the link and its target, before anything is
  created. A link that stays inside the root is allowed; the target itself is replaced, not
  written through, when it is a link.

:func:`write_npz` writes ``.npz`` archives without the wall-clock timestamps that
``numpy.savez`` puts into its zip entries, so the same arrays always give the same bytes.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from ..errors import UnsafeOutput

#: Fixed zip entry time (the earliest a zip file can hold), for byte-identical archives.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)

_ROOT: contextvars.ContextVar[Path | None] = contextvars.ContextVar("torchsph_output_root", default=None)


@contextlib.contextmanager
def output_root(root: str | os.PathLike):
    """Check every :func:`atomic_path` / :func:`safe_mkdir` inside the block against ``root``."""
    token = _ROOT.set(Path(root))
    try:
        yield Path(root)
    finally:
        _ROOT.reset(token)


def _within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_inside(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """``path`` (absolute) after checking that neither it nor a folder between ``root`` and it is a
    symbolic link to somewhere outside ``root`` (default: the active :func:`output_root`).

    A path that does not lie under ``root`` at all is one the caller named explicitly (e.g.
    ``--tensorboard /elsewhere``) and is returned unchecked. Raises
    :class:`~torchsph.errors.UnsafeOutput` naming the link.
    """
    root = _ROOT.get() if root is None else Path(root)
    p = Path(os.path.abspath(path))
    if root is None:
        return p
    base = Path(os.path.abspath(root))
    real = Path(os.path.realpath(base))
    try:
        rel = p.relative_to(base)
    except ValueError:
        return p
    cur = base
    for part in rel.parts:
        cur = cur / part
        if os.path.islink(cur):
            target = Path(os.path.realpath(cur))
            if not _within(target, real):
                raise UnsafeOutput(
                    f"{cur} is a symbolic link to {target}, outside the output folder {root}: refusing to write "
                    f"{p} through it (remove the link or choose a new --out folder)"
                )
        elif not os.path.lexists(cur):
            break  # nothing below a missing component can be a link yet
    return p


def links_leaving(root: str | os.PathLike) -> list[tuple[Path, Path]]:
    """``(link, target)`` of every symbolic link under ``root`` (not followed) whose target lies outside it."""
    base = Path(os.path.abspath(root))
    real = Path(os.path.realpath(base))
    found = []
    for folder, dirs, files in os.walk(base):
        for name in dirs + files:
            p = Path(folder) / name
            if os.path.islink(p):
                target = Path(os.path.realpath(p))
                if not _within(target, real):
                    found.append((p, target))
    return found


def safe_mkdir(folder: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """``mkdir -p folder`` after :func:`check_inside`; a file in the way raises naming it."""
    folder = check_inside(folder, root)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UnsafeOutput(f"{folder} exists and is not a folder") from None
    return folder


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, root: str | os.PathLike | None = None, fsync: bool = True):
    """Yield a temporary path in ``path``'s folder; on success (fsync and) rename it to ``path``.

    ``root``: the output folder the write must stay in (default: the active :func:`output_root`;
    none: no link check). On an exception the temporary file is removed and ``path`` is left
    untouched.
    """
    path = check_inside(path, root)
    safe_mkdir(path.parent, root)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are meant to be shared
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        check_inside(path, root)  # the folder may have changed while the file was written
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if fsync:
        _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, root=None) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path, root) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], compress: bool = True, root=None) -> Path:
    """Atomically write a ``.npz`` readable by ``np.load``, with fixed entry timestamps.

    Args:
        arrays: name -> array; object arrays are pickled (readers then need
            ``allow_pickle=True``).
        compress: deflate the entries (as ``np.savez_compressed``).
    """
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path, root) as tmp, zipfile.ZipFile(tmp, "w", compression=method) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            arr = np.asanyarray(arr)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, arr, allow_pickle=arr.dtype == object)
    return Path(path)
