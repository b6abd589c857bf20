"""Which kernels run, and the C++ CPU extension (``kan_cpu.cpp``: the rational
activation, the fused neighbour block, the k-nearest-neighbour search, and the decoder's
inference-only row kernels).

MMFLOW_KERNELS = auto (default: 'cpp' on the CPU when the extension builds, else
'compiled'), cpp, compiled (``torch.compile`` of the rational) or eager (plain PyTorch ops
everywhere; the reference the fast kernels are tested against).
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

import torch

from mmflow_data.errors import UserError

_CPP: dict[str, object] = {}
#: compiler flags; -fopenmp because at::parallel_for is inline OpenMP code, serial without it
CFLAGS = [
    "-O3",
    "-march=native",
    "-fopenmp",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fno-signed-zeros",
    "-ffinite-math-only",
    # reciprocals and square roots by the hardware's estimate and a Newton step instead of
    # a division (about 1e-7 relative): the rational's 1 / (1 + e^-x) and P / sqrt(1 + Q^2)
    "-freciprocal-math",
    "-fassociative-math",
]
#: x86 only: the estimate instructions above, and full-width AVX-512 vectors where the CPU
#: has them (GCC keeps to 256 bits by default). Together 1.4x the neighbour block's forward
#: and the rational's on the 2-core Xeon (speed_notes.md).
X86_CFLAGS = ["-mrecip=all", "-mprefer-vector-width=512"]


def compiler_flags() -> list[str]:
    """The kernels' compiler flags on this machine."""
    return CFLAGS + (X86_CFLAGS if platform.machine().lower() in ("x86_64", "amd64") else [])


FUNCTIONS = [
    "rational_forward",
    "rational_backward",
    "neighbour_forward",
    "neighbour_backward",
    "knn_forward",
    "norm_rational_forward",
    "linear_silu_forward",
]


def _cpu_tag() -> str:
    """A short hash of this CPU's model and instruction-set flags: the build uses
    -march=native, so a cache shared by different machines must not hand one CPU's
    binary to another."""

    text = platform.machine() + platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags", "Features")):
                text += line
                if line.startswith(("flags", "Features")):
                    break
    except OSError:
        pass
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def build_name(source: str, flags: list[str]) -> str:
    """The extension's cache name: this CPU's tag and a hash of the source and flags.

    torch keeps one build per name and rebuilds when the source changes, so two checkouts
    with different kernels (a worktree running a long study beside the edited one) that
    shared a name would rebuild on every alternation (about a minute each); with the
    source in the name each keeps its own cached build."""

    digest = hashlib.sha1((source + "\0" + " ".join(flags)).encode()).hexdigest()[:10]
    return f"mmflow_kan_cpu_{_cpu_tag()}_{digest}"


def cpp_extension():
    """The C++ CPU kernels, or None when they cannot be built. Built with the system
    compiler and ninja on first use (30-90 s), then cached by torch under
    ~/.cache/torch_extensions under ``build_name``: one build per CPU type, source and flags."""
    if "module" not in _CPP:
        try:
            # deferred: torch.utils.cpp_extension imports setuptools, needed only when the kernels are built
            from torch.utils.cpp_extension import load_inline

            src = Path(__file__).with_name("kan_cpu.cpp").read_text()
            flags = compiler_flags()
            _CPP["module"] = load_inline(
                name=build_name(src, flags),
                cpp_sources=[src],
                functions=FUNCTIONS,
                extra_cflags=flags,
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception:  # no compiler or ninja: other kernels take over
            _CPP["module"] = None
        else:
            _CPP["module"] = CpuOnlyKernels(_CPP["module"])
    return _CPP["module"]


class CpuOnlyKernels:
    """The C++ extension behind a check that every tensor argument is on the CPU: the
    kernels read raw CPU memory, and a CUDA or meta tensor among their arguments would be
    read as garbage instead of refused."""

    def __init__(self, module):
        self._module = module

    def __getattr__(self, name: str):
        kernel = getattr(self._module, name)

        def checked(*args):
            for i, a in enumerate(args):
                if isinstance(a, torch.Tensor) and a.device.type != "cpu":
                    raise RuntimeError(f"C++ kernel {name}: argument {i} is on {a.device}; it takes CPU tensors only")
            return kernel(*args)

        setattr(self, name, checked)  # found directly from now on
        return checked


def backend_for(x: torch.Tensor) -> str:
    """'cpp', 'compiled' or 'eager' for a tensor x, from MMFLOW_KERNELS (see the module)."""
    choice = os.environ.get("MMFLOW_KERNELS", "auto")
    if choice not in ("auto", "cpp", "compiled", "eager"):
        raise UserError(f"MMFLOW_KERNELS={choice!r}: expected auto, cpp, compiled or eager")
    if choice == "auto":
        return "cpp" if x.device.type == "cpu" and cpp_extension() is not None else "compiled"
    if choice == "cpp" and (x.device.type != "cpu" or cpp_extension() is None):
        return "compiled"
    return choice
