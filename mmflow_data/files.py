"""File safety in one place: the one atomic writer, the output folder owned by one run (an
exclusive lock, paths that cannot leave it, stale temporary files cleared, the summary
written last), the output rule by identity, and bounded reads of the files a command is given.

Every file this project writes goes through ``atomic_write``: the content lands in a
temporary file beside the target, named after the writing process, and is renamed over
the target only when complete, so a reader never sees half a file and an interrupted
run leaves at most a ``*.tmp`` that the next run of that folder clears.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import socket
import stat
import time
from pathlib import Path
from typing import Callable

from .errors import UserError, describe_os_error

#: The lock file of an output folder (``fcntl.flock``); it records who holds it.
LOCK_FILE = ".mmflow.lock"
TMP_SUFFIX = ".tmp"


class OutputError(UserError):
    """An output that cannot or must not be written; the message names the path."""


class InputError(UserError):
    """An input that cannot or must not be read (not a regular file, too large); the
    message names the path."""


def read_bounded(path: Path | str, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of ``path``, opened as a regular file of at most ``max_bytes``: a FIFO, a
    device (``/dev/zero``), a socket or an oversized file is refused with ``InputError``
    naming it, instead of blocking or filling memory. The size is
    checked on the opened file (``fstat``) and again while reading, so a file that grows
    meanwhile cannot pass. FileNotFoundError passes through."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise InputError(describe_os_error(exc, path)) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{path}: {what} is not a regular file (a FIFO, device or socket)")
        if st.st_size > max_bytes:
            raise InputError(f"{path}: {what} is {st.st_size} bytes, more than the {max_bytes} it may hold")
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:
                raise InputError(f"{path}: {what} holds more than the {max_bytes} bytes it may hold")
        return b"".join(chunks)
    finally:
        os.close(fd)


#: The longest file name most filesystems hold (bytes), where the folder cannot be asked.
NAME_MAX_BYTES = 255


def tmp_path(path: Path) -> Path:
    """The temporary sibling of ``path`` owned by this process; OutputError naming ``path``
    when its name is too long to take the temporary suffix."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}{TMP_SUFFIX}")
    try:
        limit = os.pathconf(path.parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = NAME_MAX_BYTES
    if len(os.fsencode(tmp.name)) > limit:
        name_bytes = len(os.fsencode(path.name))
        room = limit - (len(os.fsencode(tmp.name)) - name_bytes)
        raise OutputError(f"{path}: its name is {name_bytes} bytes, more than the {room} it may be here")
    return tmp


#: Whether ``atomic_write`` makes each file durable: ``fsync`` of the file before its
#: rename and of its folder after, so that a crash of the machine (not only of the process)
#: leaves the previous file or the new one, never a renamed empty file. Measured cost: see
#: ``pipelines/fsync_cost.py`` and docs/files.md.
DURABLE = True


def fsync_path(path: Path, folder: bool = False) -> None:
    """Flush ``path`` (a file, or with ``folder`` a folder's entries) to the device."""
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if folder else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path | str, content) -> Path:
    """Write ``content`` to ``path`` atomically and durably (``DURABLE``) and return ``path``.

    content: ``bytes``, ``str`` (UTF-8 text), a ``dict`` or ``list`` (JSON, indent 1), or
    a callable ``writer(tmp_path)`` that writes the file itself (HDF5, ``torch.save``,
    ``savefig``). On any failure the temporary file is removed and the error raised; the
    target is never left half-written.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; an output file cannot replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    if os.path.lexists(tmp):  # this process's own temporary name: whatever sits there (a planted link) goes
        os.unlink(tmp)
    try:
        if callable(content):
            content(tmp)
        elif isinstance(content, bytes):
            tmp.write_bytes(content)
        elif isinstance(content, str):
            tmp.write_text(content, encoding="utf-8")
        elif isinstance(content, (dict, list)):
            tmp.write_text(json.dumps(content, indent=1, default=str), encoding="utf-8")
        else:
            raise TypeError(f"atomic_write: cannot write a {type(content).__name__}")
        if DURABLE:
            fsync_path(tmp)
        os.replace(tmp, path)
        if DURABLE:
            fsync_path(path.parent, folder=True)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, Exception) and disk_full(exc, path.parent):
            raise OutputError(f"{path}: no space left on the device; nothing half-written was kept") from None
        raise
    return path


def refuse_irregular(path: Path, st: os.stat_result) -> None:
    """OutputError unless ``st`` (of ``path``, not followed) is a regular file of its own:
    a symlink, FIFO, device or hard link there would send a write somewhere else."""
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{path}: is a symbolic link; refusing to write through it (remove it)")
    if not stat.S_ISREG(st.st_mode):
        raise OutputError(f"{path}: is not a regular file (a FIFO, device or folder); refusing to write to it")
    if st.st_nlink > 1:
        raise OutputError(f"{path}: is a hard link of another file; refusing to write to it")


def check_log_file(path: Path | str) -> None:
    """Before a run that appends to the log ``path``: refuse it now, not at the first line,
    when something other than a regular file of its own sits there."""
    if os.path.lexists(path):
        refuse_irregular(Path(path), os.lstat(path))


def append_line(path: Path | str, line: str) -> None:
    """Append ``line`` and a newline to the log file ``path`` (created if absent), never
    through a symlink, into a FIFO or device, or into a hard link of another file: an
    appended log is the one output that is not replaced whole."""
    fd = open_in_place(Path(path), os.O_WRONLY | os.O_APPEND)
    try:
        os.write(fd, (line + "\n").encode("utf-8"))
    finally:
        os.close(fd)


def open_in_place(path: Path, flags: int) -> int:
    """``path`` opened (created if absent) for a write in place, not through a replacement:
    never through a symlink (``O_NOFOLLOW``), never blocking on a FIFO, and OutputError
    naming it unless it is a regular file of its own (``refuse_irregular``)."""
    try:
        fd = os.open(path, flags | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OutputError(f"{path}: is a symbolic link; refusing to write through it (remove it)") from None
        if exc.errno == errno.EISDIR:
            raise OutputError(f"{path}: is a folder; remove it") from None
        raise OutputError(describe_os_error(exc, path)) from None
    try:
        refuse_irregular(path, os.fstat(fd))
    except OutputError:
        os.close(fd)
        raise
    return fd


#: Less free space than this (bytes) after a failed write counts as a full disk.
FULL_DISK_BYTES = 1 << 20


def disk_full(exc: Exception, folder: Path) -> bool:
    """Whether a failed write failed for lack of space: ENOSPC itself, or a library's
    wrapped error (HDF5 and torch report 'errno = 28' inside a RuntimeError) on a
    device that now has less than FULL_DISK_BYTES free."""

    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        return True
    text = str(exc)
    if "No space left" in text or "errno = 28" in text:
        return True
    try:
        return shutil.disk_usage(folder).free < FULL_DISK_BYTES and isinstance(exc, (OSError, RuntimeError))
    except OSError:
        return False


def safe_relative(name: str, what: str = "name") -> str:
    """``name`` when it is a relative path that stays where it is put (no '..', not
    absolute, no empty or '.' parts); ValueError naming it otherwise."""
    if not isinstance(name, str) or not name:
        raise OutputError(f"{what} {name!r} is not a non-empty string")
    parts = name.replace("\\", "/").split("/")
    if (
        name.startswith(("/", "\\"))
        or os.path.isabs(name)
        or any(p in ("", ".", "..") for p in parts)
        or "\x00" in name
    ):
        raise OutputError(f"{what} {name!r} must be a plain relative name (no '..', no absolute path)")
    return name


def real(path: Path | str) -> Path:
    """The absolute path with every symlink resolved (``os.path.realpath``). Unlike
    ``Path.resolve`` it never raises: a link loop (a frame linked to itself) stays as
    spelled, and opening it then fails with an error that names it."""
    return Path(os.path.realpath(path))


def without_tail(path: Path | str, tail: str) -> Path | None:
    """``path`` less the trailing components of the relative path ``tail`` (a raw root from
    a sequence's source folder and its id), or None when ``path`` is not absolute or does
    not end in ``tail`` with something before it."""
    path, parts = Path(path), Path(tail).parts
    if not parts or not path.is_absolute() or len(path.parts) <= len(parts) or path.parts[-len(parts) :] != parts:
        return None
    return Path(*path.parts[: -len(parts)])


def identity(path: Path | str, follow: bool = True) -> tuple[int, int] | None:
    """(device, inode) of what ``path`` points to (symlinks followed; with ``follow``
    False, of the directory entry itself), or None when nothing is there: two paths with
    one identity are one file or folder, however they are spelled (a symlink, a hard link,
    a bind mount, '..')."""
    try:
        st = os.stat(path, follow_symlinks=follow)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _identities_above(path: Path | str) -> set[tuple[int, int]]:
    """The identities of ``path``'s existing ancestors (not ``path`` itself), along both its
    spelled and its resolved chain of folders."""
    spelled = Path(os.path.abspath(path))
    real = Path(os.path.realpath(path))
    return {i for q in {*spelled.parents, *real.parents} if (i := identity(q)) is not None}


def refuse_overlap(output: Path, inputs: list[Path]) -> None:
    """OutputError, naming both paths, when ``output`` is, contains or lies inside one of
    ``inputs``: writing or clearing it could then destroy an input. Judged by what the paths
    resolve to (``os.path.realpath``) and by identity (device and inode, ``identity``), so a
    symlink anywhere on the way, a hard link, a bind mount or '..' in a name all count."""
    out_real = Path(os.path.realpath(output))
    out_id, out_above = identity(output), _identities_above(output)
    for given in inputs:
        src = Path(os.path.realpath(given))
        src_id = identity(given)
        if out_real == src or (out_id is not None and out_id == src_id):
            raise OutputError(f"{output}: is an input of this command ({given}); refusing to replace it")
        if src in out_real.parents or (src_id is not None and src_id in out_above):
            raise OutputError(f"{output}: refusing to write inside the input {given}")
        if out_real in src.parents or (out_id is not None and out_id in _identities_above(given)):
            raise OutputError(f"{output}: refusing to write into a folder that holds the input {given}")


def remove_output(path: Path) -> None:
    """Remove one entry of an output folder: a symlink is removed itself, never what it
    points to; a folder is removed with everything in it (``shutil.rmtree`` follows no
    link inside it); nothing there is fine."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


def check_output_file(output: Path | str, inputs=(), suffixes: tuple[str, ...] = (), option: str = "output") -> Path:
    """``output`` (a file one command writes), checked before anything is written: not a
    folder, ending in one of ``suffixes`` (the formats its writer can produce; any when
    empty), and not being, holding or lying inside one of ``inputs``. Returns it."""
    out = Path(output)
    if out.is_dir():
        raise OutputError(f"{out}: {option} names a folder; give a file name")
    refuse_overlap(real(out), [real(p) for p in inputs if p is not None])
    if suffixes and out.suffix.lower() not in suffixes:
        raise OutputError(
            f"{out}: {option} writes {' or '.join(s.lstrip('.').upper() for s in suffixes)}; "
            f"name it with {' or '.join(suffixes)}"
        )
    return out


#: How often a run tries to lock a lock file that the previous run removed as it ended.
LOCK_ATTEMPTS = 5
#: How long (s) a refused run waits for the holder to write its name: the holder writes it
#: just after it takes the lock.
HOLDER_WAIT_S = 1.0


def lock_holder(fd: int) -> str:
    """Who holds the lock file ``fd`` (the name its holder wrote), waiting up to
    HOLDER_WAIT_S for a holder that has taken the lock but not written yet."""
    deadline = time.monotonic() + HOLDER_WAIT_S
    while True:
        holder = os.pread(fd, 512, 0).decode(errors="replace").strip()
        if holder or time.monotonic() > deadline:
            return holder or "another process"
        time.sleep(0.02)


def _fd_identity(fd: int) -> tuple[int, int]:
    st = os.fstat(fd)
    return st.st_dev, st.st_ino


class OutputFolder:
    """An output folder owned by one run, as a context manager.

    On entry: refuses a folder that is, holds or lies inside a ``source`` (the command's
    inputs: the user's raw data, the shards being read), creates the
    folder, and takes an exclusive lock (``LOCK_FILE``); a second run on the same folder
    fails at once with who holds it. While held, ``path(*parts)`` builds paths that
    cannot leave the folder, and ``clear_stale(path)`` removes the temporaries of
    ``path`` that interrupted runs left (only this run can own any now).
    """

    def __init__(self, out_dir: Path | str, source=None, command: str = "mmflow"):
        """``source``: one input path or several (the command's inputs)."""
        self.out_dir = real(out_dir)
        sources = [] if source is None else [source] if isinstance(source, (str, Path)) else list(source)
        self.sources = [real(s) for s in sources]
        self.command = command
        self._fd: int | None = None

    def __enter__(self) -> "OutputFolder":
        refuse_overlap(self.out_dir, self.sources)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.out_dir)) from None
        self._fd = take_lock(
            self.out_dir / LOCK_FILE, self.command, f"{self.out_dir}: in use by {{}}; one run per output folder"
        )
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            release_lock(self.out_dir / LOCK_FILE, self._fd)
            self._fd = None

    def path(self, *parts: str) -> Path:
        """OUT_DIR/parts..., each part checked by ``safe_relative``; never outside OUT_DIR."""
        for p in parts:
            safe_relative(p, "output path part")
        out = self.out_dir.joinpath(*parts)
        if self.out_dir not in real(out).parents:
            raise OutputError(f"{out}: leaves the output folder {self.out_dir}")
        return out

    def clear_stale(self, path: Path) -> None:
        """Remove the temporaries of ``path`` left by interrupted runs (safe: this run
        holds the folder's lock, so no other run of ours is writing them)."""
        if self._fd is None:
            raise RuntimeError("OutputFolder.clear_stale outside its 'with' block")
        for stale in path.parent.glob(f"{path.name}*{TMP_SUFFIX}") if path.parent.is_dir() else ():
            if re.fullmatch(re.escape(path.name) + r"(\.\d+)?" + re.escape(TMP_SUFFIX), stale.name):
                stale.unlink(missing_ok=True)


def take_lock(lock: Path, command: str, busy: str) -> int:
    """An exclusive ``flock`` on the lock file ``lock`` (created), naming its holder
    (``command``, pid and host) in it; OutputError ``busy`` (formatted with the holder) when
    another run holds it. Returns the lock's descriptor for ``release_lock``."""
    for _ in range(LOCK_ATTEMPTS):
        fd = open_in_place(lock, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = lock_holder(fd)
            os.close(fd)
            raise OutputError(busy.format(holder)) from None
        if identity(lock, follow=False) == _fd_identity(fd):
            break
        os.close(fd)  # the run that held it ended and removed it meanwhile: lock the new file
    else:
        raise OutputError(f"{lock}: the lock file keeps being replaced; is another program using this folder?")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{command} (pid {os.getpid()} on {socket.gethostname()})\n".encode(), 0)
    return fd


def release_lock(lock: Path, fd: int) -> None:
    """Remove the lock file ``take_lock`` made (while still held, so that no other run
    locks a file that is gone) and release it."""
    if identity(lock, follow=False) == _fd_identity(fd):
        lock.unlink(missing_ok=True)
    os.close(fd)  # closing releases the flock


class OutputFile:
    """A single output file owned by one run, as a context manager: an exclusive lock on
    ``.<name>.mmflow.lock`` beside it, so that two runs writing the same file fail at once
    instead of one silently replacing the other's."""

    def __init__(self, path: Path | str, command: str = "mmflow"):
        self.path = Path(path)
        self.lock = self.path.with_name(f".{self.path.name}{LOCK_FILE}")
        self.command = command
        self._fd: int | None = None

    def __enter__(self) -> "OutputFile":
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.path.parent)) from None
        self._fd = take_lock(self.lock, self.command, f"{self.path}: being written by {{}}; one writer per output file")
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            release_lock(self.lock, self._fd)
            self._fd = None


def plan_outputs(
    folder: OutputFolder, items, target: Callable[[object], tuple[str, ...]], redo_reason: Callable[[Path], str | None]
):
    """The resumable-run skeleton: for each item its output path ``folder.path(*target(item))``
    (contained), stale temporaries cleared, and ``redo_reason(path)`` (None when the
    output is complete). Returns (to do as (item, path, reason), done as (item, path))."""
    todo, done = [], []
    for item in items:
        path = folder.path(*target(item))
        folder.clear_stale(path)
        reason = redo_reason(path)
        if reason is None:
            done.append((item, path))
        else:
            todo.append((item, path, reason))
    return todo, done
