"""``diff-model`` as one rank of a torchrun job that cannot see its run's checkpoint (as on
a node without the shared filesystem): the rank named by MMFLOW_HIDE_CHECKPOINT_FROM_RANK
finds no ``checkpoint.pt``. Run by tests/diff_model/test_gpu_path.py."""

import os
import pathlib
import sys

if os.environ.get("RANK") == os.environ.get("MMFLOW_HIDE_CHECKPOINT_FROM_RANK"):
    exists = pathlib.Path.exists
    pathlib.Path.exists = lambda self, *a, **k: self.name != "checkpoint.pt" and exists(self, *a, **k)

from diff_model.cli import main  # noqa: E402  (after the patch, as on that node)

sys.exit(main())
