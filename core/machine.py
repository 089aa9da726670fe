"""What the results' timings depend on: the CPU's model and whether it computes bfloat16 natively.

Machines of one kind here have come with different CPUs, and SA-Net's training time differs
several-fold between them (bfloat16 on a CPU with AMX against float32 on one without; ``docs/RESULTS.md``),
so a time is only meaningful beside the CPU that measured it. Kept free of torch imports.
"""

from __future__ import annotations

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
    """The CPU's model name (Linux's ``/proc/cpuinfo``; elsewhere what :func:`platform.processor` says)."""
    found = re.search(r"^model name\s*:\s*(.+)$", _cpuinfo(), re.MULTILINE)
    return found.group(1).strip() if found else (platform.processor() or platform.machine())


def cpu_has_bf16() -> bool:
    """Whether the CPU computes bfloat16 natively: x86's AMX or AVX512-BF16, as ``/proc/cpuinfo`` lists
    them (elsewhere torch emulates bfloat16, slower than float32)."""
    return re.search(r"\b(amx_bf16|avx512_bf16)\b", _cpuinfo()) is not None
