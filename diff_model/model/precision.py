"""Where mixed precision must not reach: computations on absolute radar coordinates.

Returns lie about 3.5 m from the radar, and a person moves millimetres a frame. bfloat16
holds 3.5 m to 2 cm (fp16 to 2 mm), so any product of absolute coordinates in low
precision (the cost volume's coordinate term, part centroids, kNN distances, FLOT's
transport) loses the motion it is there to measure. These run in float32 with autocast
off; outside autocast, on float32 tensors, nothing changes.
"""

from __future__ import annotations

import functools

import torch


def autocast_kind(dev: torch.device) -> str:
    """The autocast device type of ``dev``: its own, but 'cpu' for the meta device (shapes
    only, which the device-placement smoke tests run on and autocast does not know)."""
    return "cpu" if dev.type == "meta" else dev.type


#: The floating types a float32 region widens (float64 stays as it is).
HALF_TYPES = (torch.float16, torch.bfloat16)


def _float32(value):
    if isinstance(value, torch.Tensor) and value.dtype in HALF_TYPES:
        return value.float()
    if isinstance(value, (list, tuple)):
        return type(value)(_float32(v) for v in value)
    return value


def float32_region(fn):
    """``fn`` run with autocast off and its floating tensor arguments (also inside lists
    and tuples) widened from half precision to float32; float32 and float64 stay as they are."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        dev = next((a.device for a in _tensors(args, kwargs)), torch.device("cpu"))
        with torch.autocast(device_type=autocast_kind(dev), enabled=False):
            return fn(*(_float32(a) for a in args), **{k: _float32(v) for k, v in kwargs.items()})

    return run


def _tensors(args, kwargs):
    for value in (*args, *kwargs.values()):
        if isinstance(value, torch.Tensor):
            yield value
        elif isinstance(value, (list, tuple)):
            yield from (v for v in value if isinstance(v, torch.Tensor))
