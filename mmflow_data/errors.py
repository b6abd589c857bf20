"""The error boundary of the command lines. Expected failures (a bad file, a bad shard,
a bad option, a full disk, a missing permission) become one line naming the path and
the cause, and exit status 2; anything else is a bug and keeps its traceback. Set
``--debug`` (or ``MMFLOW_DEBUG=1``) to see the traceback of every error."""

from __future__ import annotations

import errno
import os
import sys

import click
from tqdm import tqdm

#: Exit status of an expected failure (click uses 2 for usage errors too).
EXIT_FAILURE = 2


class UserError(ValueError):
    """Base of every expected, user-facing error of this project; its message names the
    file or option at fault."""


def describe_os_error(exc: OSError, path=None) -> str:
    """One line for an OS error (disk full, permission, missing file), with its path."""
    if exc.errno is None:  # raised with a message of ours (e.g. FileExistsError("... not empty"))
        return str(exc)
    where = path or exc.filename or "?"
    if exc.errno == errno.ENOSPC:
        return f"{where}: no space left on the device"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{where}: not writable or readable here ({exc.strerror})"
    if exc.errno in (errno.EEXIST, errno.ENOTDIR):
        return f"{where}: a file is in the way where a folder is needed"
    if exc.errno == errno.ENOENT:
        return f"{where}: no such file or folder"
    return f"{where}: {exc.strerror or exc}"


def allocator_failed(exc: BaseException) -> bool:
    """Whether ``exc`` is torch's out-of-memory error: ``torch.OutOfMemoryError`` (CUDA) or
    the CPU allocator's RuntimeError, told apart by name and text so that this module needs
    no torch."""
    if type(exc).__name__ == "OutOfMemoryError":
        return True
    return isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc)


def expected_message(exc: BaseException) -> str | None:
    """The one-line message of an expected error, or None for a bug."""
    if isinstance(exc, UserError):
        return str(exc)
    if isinstance(exc, OSError):
        return describe_os_error(exc)
    if isinstance(exc, MemoryError) or allocator_failed(exc):
        detail = f" ({str(exc).strip().splitlines()[0][:120]})" if str(exc).strip() else ""  # how much it asked for
        return f"out of memory{detail}; ask for less: fewer frames, sequences or points, or a smaller batch or model"
    return None


def debug_enabled() -> bool:
    return os.environ.get("MMFLOW_DEBUG", "") not in ("", "0")


def clear_progress_bars() -> None:
    """Close every open tqdm bar, clearing its line, so that an error line starts a line
    of its own (a bar left open by an exception would also redraw after it)."""
    for bar in list(getattr(tqdm, "_instances", ())):
        bar.leave = False
        bar.close()


class _Guarded:
    """Ends expected errors with one line and exit 2 (mixed into click commands)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except BrokenPipeError:  # the reader went away (``| head``): nothing left to say
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(0)
        except Exception as exc:  # noqa: BLE001 - sorted into expected errors and bugs below
            msg = expected_message(exc)
            if msg is None or debug_enabled():
                raise
            clear_progress_bars()
            click.echo(f"error: {msg}", err=True)
            sys.exit(EXIT_FAILURE)


class GuardedGroup(_Guarded, click.Group):
    """A click group whose commands end expected errors with one line and exit 2."""


class GuardedCommand(_Guarded, click.Command):
    """A click command (the pipelines) that ends expected errors with one line and exit 2."""


def debug_option(f):
    """``--debug``: full tracebacks (sets MMFLOW_DEBUG=1 for this process)."""

    def enable(ctx, param, value):
        if value:
            os.environ["MMFLOW_DEBUG"] = "1"
        return value

    return click.option(
        "--debug",
        is_flag=True,
        expose_value=False,
        is_eager=True,
        callback=enable,
        help="Show the full traceback of any error (or set MMFLOW_DEBUG=1).",
    )(f)


class FiniteFloatRange(click.FloatRange):
    """A float option that must be a finite number within the range: click's own
    ``FloatRange`` lets NaN through (every comparison with NaN is false) and takes ``inf``
    when the range is open above."""

    name = "finite float range"

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if number != number or number in (float("inf"), float("-inf")):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number
