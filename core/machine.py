"""What the results' timings depend on: the CPU's model and whether it computes bfloat16 natively; and
how the process's memory allocator treats a training loop's freed tensors.

Machines of one kind here have come with different CPUs, and SA-Net's training time differs
several-fold between them (bfloat16 on a CPU with AMX against float32 on one without; ``docs/RESULTS.md``),
so a time is only meaningful beside the CPU that measured it. Kept free of torch imports.
"""

from __future__ import annotations

import ctypes
import os
import platform
import re
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo() -> str:
    try:
        return CPUINFO.read_text()
    except OSError:  # not Linux
        return ""


def cpu_model() -> str:
    """The CPU's model name (Linux's ``/proc/cpuinfo``; elsewhere what :func:`platform.processor` says).
    A name without a number, as virtual machines give ("AMD EPYC"), gets the CPU's family and model numbers:
    here "AMD EPYC" has named a CPU without bfloat16 instructions and a later one (family 26) with them."""
    info = _cpuinfo()
    found = re.search(r"^model name\s*:\s*(.+)$", info, re.MULTILINE)
    if not found:
        return platform.processor() or platform.machine()
    name = found.group(1).strip()
    family = re.search(r"^cpu family\s*:\s*(\d+)$", info, re.MULTILINE)
    model = re.search(r"^model\s*:\s*(\d+)$", info, re.MULTILINE)
    if re.search(r"\d", name) or not (family and model):
        return name
    return f"{name} (family {family.group(1)}, model {model.group(1)})"


def cpu_and_cores() -> str:
    """The CPU's model and this machine's core count, e.g. "AMD EPYC, 2 cores": a benchmark's ``machine``."""
    return f"{cpu_model()}, {os.cpu_count()} cores"


def cpu_has_bf16() -> bool:
    """Whether the CPU computes bfloat16 natively: x86's AMX or AVX512-BF16, as ``/proc/cpuinfo`` lists
    them (elsewhere torch emulates bfloat16, slower than float32)."""
    return re.search(r"\b(amx_bf16|avx512_bf16)\b", _cpuinfo()) is not None


#: glibc's ``mallopt`` parameters (``malloc.h``).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: The largest block glibc will serve from its heap rather than a fresh ``mmap`` (its ceiling on 64-bit).
KEPT_BLOCK_BYTES = 32 << 20
#: How much freed memory at the heap's top glibc keeps before handing it back to the system.
KEPT_HEAP_BYTES = 1 << 30


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks of up to :data:`KEPT_BLOCK_BYTES` in its heap for reuse, where
    by default it maps many of them afresh and unmaps them on free; returns whether it took effect (False
    off glibc). A training step allocates and frees the same activations every time (an SA-Net fast-preset
    step's largest, 12 MiB), and each fresh mapping costs a page fault per 4 KiB touched: on a 2-core
    AVX-512 Xeon such a step made about 9000 minor faults and 40 ms of system time, with this 200 and 4 ms.
    There fold 1 of 3000 episodes with ``sanet train --preset fast`` took 402 s of epochs against 547 s with
    malloc's defaults, to the same validation losses (``docs/RESULTS.md``). The price is up to
    :data:`KEPT_HEAP_BYTES` of freed memory the process keeps resident."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, KEPT_BLOCK_BYTES) and libc.mallopt(_M_TRIM_THRESHOLD, KEPT_HEAP_BYTES))
    except (OSError, AttributeError):  # no glibc (macOS, musl), or one without mallopt
        return False
