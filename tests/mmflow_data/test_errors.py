"""``mmflow_data.errors``: the one line an expected failure is turned into."""

import numpy as np


def test_out_of_memory_says_how_much_was_asked_for():
    from mmflow_data.errors import expected_message

    try:
        np.empty((1 << 50,), np.float64)
    except MemoryError as exc:
        line = expected_message(exc)
    assert line.startswith("out of memory (Unable to allocate 8.00 PiB") and "fewer frames" in line, line
