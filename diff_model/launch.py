"""``diff-model-launch``: torchrun for ``diff-model train``, ending a failed run in one line.

It takes torchrun's own options, then the ``diff-model`` command::

    diff-model-launch --nproc_per_node 4 train --shards shards --config paper --out runs/paper

and runs torchrun's launcher (``torch.distributed.run.run``) on ``-m diff_model.cli train ...``.
When a rank fails, each failing rank has already printed its one ``error:`` line, and
torchrun itself ends in a ``ChildFailedError`` traceback: it raises that from its launcher
whatever its options (measured with torch 2.13: a rank that exits with status 2 gives the
traceback and exit status 1). Here that error is caught and answered with one line naming
the first failing rank and its status, which becomes the exit status.

Plain ``torchrun -m diff_model.cli train ...`` runs the same training; only its ending on a
failure differs.
"""

from __future__ import annotations

import sys

#: The diff-model commands that run under torchrun (the others run in one process).
DISTRIBUTED_COMMANDS = ("train",)
#: The exit status when a rank was killed by a signal (its own status is negative).
KILLED_STATUS = 1


def torchrun_argv(argv: list[str]) -> list[str]:
    """torchrun's argument list for ``argv`` (torchrun options, then a diff-model command):
    ``-m diff_model.cli`` goes in before the command."""
    at = next((i for i, a in enumerate(argv) if a in DISTRIBUTED_COMMANDS), None)
    if at is None:
        raise SystemExit(
            f"error: diff-model-launch: give torchrun's options, then one of {', '.join(DISTRIBUTED_COMMANDS)} "
            "and its options (diff-model-launch --nproc_per_node 4 train --shards ...)"
        )
    return [*argv[:at], "-m", "diff_model.cli", *argv[at:]]


def failure_line(exc) -> tuple[str, int]:
    """The one line and exit status of torchrun's ``ChildFailedError``: the first rank that
    failed (by time) and how."""
    rank, failure = exc.get_first_failure()
    code = failure.exitcode
    how = f"exited with status {code}" if code >= 0 else f"was killed by signal {-code}"
    line = f"error: diff-model train: rank {rank} {how} (its error line is above); torchrun stopped the other ranks"
    return line, code if code > 0 else KILLED_STATUS


def main(argv: list[str] | None = None) -> None:
    # deferred: torch's launcher imports torch (4 s), which the usage line above does not need
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import get_args_parser, run

    args = get_args_parser().parse_args(torchrun_argv(sys.argv[1:] if argv is None else argv))
    try:
        run(args)
    except ChildFailedError as exc:
        line, code = failure_line(exc)
        print(line, file=sys.stderr)
        raise SystemExit(code) from None


if __name__ == "__main__":
    main()
