"""Durable, atomic file writes: a unique temp file in the target's folder, fsync, rename, fsync of the folder.

A reader sees the old file or the new one, never half of one, after a kill and after a power loss; two writers
never share a temp name; and no write goes through a symbolic link, so a downloaded folder holding
``metrics.jsonl -> ~/.bashrc`` cannot make flowdpt overwrite the user's file. Temp names end in ``.partial``
(directories in ``.tmp``), the suffixes that collection and ``data check`` already treat as unfinished.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import shutil
import tempfile
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Iterator

from .errors import FlowDPTError

_UMASK = os.umask(0)
os.umask(_UMASK)


def refuse_symlink(path: str | Path) -> None:
    """A FlowDPTError naming ``path`` if it is a symbolic link (a write would land wherever it points)."""
    if os.path.islink(path):
        raise FlowDPTError(f"{path}: is a symbolic link (to {os.readlink(path)}); refusing to write through it, "
                           f"remove the link or choose another output folder")


def real_dirs(root: str | Path, path: str | Path) -> Path:
    """Create ``path``'s folders below ``root`` (which the user chose, and may be a link), refusing any of
    them that is a symbolic link: a downloaded ``jobs -> /elsewhere`` would put every write there."""
    root, path = Path(root), Path(path)
    cur = root
    for part in path.relative_to(root).parts:
        cur = cur / part
        refuse_symlink(cur)
        cur.mkdir(parents=True, exist_ok=True)
    return path


def fsync_dir(directory: str | Path) -> None:
    """Make a rename or a new entry in ``directory`` durable (a no-op where folders cannot be opened)."""
    with suppress(OSError):
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def fsync_file(path: str | Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".partial") -> Iterator[Path]:
    """Yield a fresh temp path beside ``path`` for writers that need a file name (h5py, safetensors,
    torch.save, numpy); when the block ends without an error it is fsynced and renamed onto ``path``.
    On an error the temp file is removed and ``path`` is untouched."""
    path = Path(path)
    refuse_symlink(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)  # O_EXCL: no link
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # what a plain open() would have created, not mkstemp's 0600
        yield tmp
        if tmp.is_symlink() or not tmp.is_file():
            raise FlowDPTError(f"{tmp}: the temp file was replaced while {path.name} was being written")
        fsync_file(tmp)
        refuse_symlink(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def remove_temps(folder: str | Path, names: set[str]) -> None:
    """Remove ``atomic_path``'s temp files (``.<name>.<random>.partial``) of the files ``names`` in ``folder``:
    what a killed writer left. Only for a writer that no live process shares the files with (it holds their
    folder's lock)."""
    for p in Path(folder).glob(".*.partial"):
        if p.name[1:-len(".partial")].rsplit(".", 1)[0] in names:
            p.unlink(missing_ok=True)


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` atomically and durably."""
    raw = data.encode() if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(raw)


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a fresh temp folder beside ``path``; on success every file in it and the folder are fsynced and
    it is renamed onto ``path``, replacing a folder of that name (``path`` may not be a symbolic link). On an
    error it is removed and ``path`` is untouched."""
    path = Path(path)
    refuse_symlink(path)
    tmp = Path(tempfile.mkdtemp(prefix=f"{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_UMASK)
        yield tmp
        for p in tmp.rglob("*"):
            if p.is_file() and not p.is_symlink():
                fsync_file(p)
        fsync_dir(tmp)
        refuse_symlink(path)
        if path.is_dir():  # an older copy under the same name (a checkpoint of one step saved again)
            shutil.rmtree(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def open_append(path: str | Path) -> IO[str]:
    """``open(path, "a")`` that refuses a symbolic link (O_NOFOLLOW) instead of appending to its target."""
    refuse_symlink(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o666)
    except OSError as e:
        refuse_symlink(path)  # replaced by a link since the check
        raise FlowDPTError(f"{path}: cannot open for appending ({e.strerror})") from None
    return os.fdopen(fd, "a")


def cache_dir() -> Path:
    """flowdpt's per-user folder: ``$FLOWDPT_CACHE``, else ``~/.cache/flowdpt``."""
    return Path(os.environ.get("FLOWDPT_CACHE") or Path.home() / ".cache" / "flowdpt")


def file_signature(path: str | Path) -> str:
    """HMAC-SHA-256 of a file's bytes under a secret key kept in this user's cache folder (made on first use,
    readable by the user only). A folder from elsewhere can carry a checksum file naming its own files'
    SHA-256, but not a signature: only this user's flowdpt can make one."""
    key_path = cache_dir() / "signing.key"
    if not key_path.exists():
        key_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        except FileExistsError:
            pass  # another process made it first
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(secrets.token_bytes(32))
                f.flush()
                os.fsync(f.fileno())
    refuse_symlink(key_path)
    key = key_path.read_bytes()
    if len(key) != 32:
        raise FlowDPTError(f"{key_path}: a signing key is 32 bytes, found {len(key)}; remove it (files signed "
                           f"with it will have to be written again)")
    return "hmac-sha256:" + _hexdigest(hmac.new(key, digestmod=hashlib.sha256), path)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes: collect records it per history, readers compare it (a flipped bit in
    an array is valid HDF5 holding a wrong number; only a checksum tells)."""
    return _hexdigest(hashlib.sha256(), path)


def _hexdigest(h, path: str | Path) -> str:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
