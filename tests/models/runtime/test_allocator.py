"""The fit keeps freed memory for reuse instead of faulting fresh pages in for every batch."""

import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

# Three rounds of allocating, touching and freeing 30 blocks of 4 MiB (the filter's activations
# are of that size); prints the page faults of the last round. "plain" pins glibc's default
# thresholds (128 KiB) without their dynamic adjustment, which made the baseline depend on what the
# process had freed before (in one suite run it kept the memory too): a baseline that gives it back.
CYCLES = """
import ctypes, resource, sys, torch
from models.runtime import allocator
if sys.argv[1] == "retain":
    assert allocator.retain_freed_memory() and allocator.retain_freed_memory()
else:
    libc = ctypes.CDLL(None)
    assert libc.mallopt(allocator.M_MMAP_THRESHOLD, 128 << 10) and libc.mallopt(allocator.M_TRIM_THRESHOLD, 128 << 10)
def cycle():
    blocks = [torch.empty(1 << 20).fill_(1.0) for _ in range(30)]
    del blocks
cycle(); cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
cycle()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _last_round_faults(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", CYCLES, mode],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's mallopt")
def test_freed_blocks_are_reused_without_faulting_their_pages_in_again():
    plain, retained = _last_round_faults("plain"), _last_round_faults("retain")
    assert plain > 20_000  # 120 MiB of fresh pages: the allocator gave the memory back
    assert retained < plain / 5
