"""The CPU facts that timings are recorded beside."""

import subprocess
import sys
from pathlib import Path

import pytest

from kukapick import machine

XEON_AMX = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
flags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""
XEON_AVX512 = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu avx2 avx512f avx512bw avx512_vnni
"""


@pytest.fixture
def cpuinfo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "cpuinfo"
    monkeypatch.setattr(machine, "CPUINFO", path)
    return path


def test_the_model_name_and_bfloat16_come_from_cpuinfo(cpuinfo: Path):
    cpuinfo.write_text(XEON_AMX)
    assert machine.cpu_model() == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz" and machine.cpu_has_bf16()
    cpuinfo.write_text(XEON_AVX512)  # AVX-512 without its bfloat16 extension: torch emulates bfloat16
    assert machine.cpu_model() == "Intel(R) Xeon(R) Processor @ 2.00GHz" and not machine.cpu_has_bf16()


def test_a_model_name_without_a_number_gets_the_family_and_model(cpuinfo: Path):
    cpuinfo.write_text("processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
                       "flags\t\t: fpu avx2 avx512f avx512_bf16\n")
    assert machine.cpu_model() == "AMD EPYC (family 26, model 2)" and machine.cpu_has_bf16()
    cpuinfo.write_text("processor\t: 0\ncpu family\t: 6\nmodel\t\t: 143\n" + XEON_AMX.split("\n", 1)[1])
    assert machine.cpu_model() == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz"  # a numbered name as it is


def test_without_cpuinfo_the_model_is_platforms_and_bfloat16_is_not_assumed(cpuinfo: Path):
    assert not cpuinfo.exists()
    assert machine.cpu_model() and not machine.cpu_has_bf16()


# 10 rounds of four 12 MiB arrays, allocated, touched and freed, as a training step's activations are;
# prints the minor page faults they cost. Transparent huge pages are off for the process (prctl
# PR_SET_THP_DISABLE): NumPy asks for them on large arrays, and how many a fault maps depends on how
# fragmented the machine's memory is (with a training run beside it, the kept memory faulted 8199 times
# against the default's 26057; without huge pages, 12287 against 122618 every time).
ALLOCATIONS = """
import ctypes, resource, sys
import numpy as np
from kukapick.machine import keep_freed_memory
ctypes.CDLL(None).prctl(41, 1, 0, 0, 0)
if sys.argv[1] == "keep":
    assert keep_freed_memory()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    arrays = [np.ones(3 << 20, np.float32) for _ in range(4)]
    del arrays
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_keeping_freed_memory_spares_the_page_faults_of_reallocating_it():
    def faults(mode: str) -> int:
        return int(subprocess.run([sys.executable, "-c", ALLOCATIONS, mode], capture_output=True, text=True,
                                  check=True).stdout)

    default, kept = faults("default"), faults("keep")
    # each fresh 12 MiB mapping faults once per 4 KiB page touched (3072); kept, only the first round's do
    assert kept * 4 < default, (kept, default)


def test_keeping_freed_memory_reports_false_without_glibc(monkeypatch: pytest.MonkeyPatch):
    def no_libc(name: str):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setattr(machine.ctypes, "CDLL", no_libc)
    assert machine.keep_freed_memory() is False
