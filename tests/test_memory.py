"""qsgf.memory: with freed memory retained, a large buffer allocated again after it was freed
faults no pages in; with glibc's defaults every one of its pages is faulted in again. Each case
runs in a process of its own, since the setting applies to the whole process."""

import json
import subprocess
import sys

import pytest

from qsgf.memory import _glibc

pytestmark = pytest.mark.skipif(_glibc() is None, reason="mallopt is glibc's")

# Allocate, fill and free 64 MiB of float32 (past glibc's largest mmap threshold of 32 MiB),
# then 60 MiB (which the freed block holds, with room for the allocator's alignment); report
# the page faults of the second buffer.
SCRIPT = """
import json, resource, sys
import torch
from qsgf.memory import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for mib in (64, 60):
    before = faults()
    x = torch.empty(mib * 2**18).fill_(1.0)
    del x
print(json.dumps({"applied": applied, "faults": faults() - before}))
"""

PAGES = 60 * 2**20 // 4096


def second_allocation(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_retained_memory_is_reused_without_page_faults():
    retained = second_allocation("retain")
    assert retained["applied"] is True
    assert retained["faults"] < PAGES // 20


def test_glibc_default_faults_a_large_buffer_in_again():
    assert second_allocation("default")["faults"] > PAGES // 2
