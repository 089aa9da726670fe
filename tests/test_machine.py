"""The CPU facts that timings are recorded beside."""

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


def test_without_cpuinfo_the_model_is_platforms_and_bfloat16_is_not_assumed(cpuinfo: Path):
    assert not cpuinfo.exists()
    assert machine.cpu_model() and not machine.cpu_has_bf16()
