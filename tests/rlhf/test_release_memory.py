"""release_memory (issue 14): with glibc's mmap threshold fixed, freed activation-sized tensors leave RSS.

A smoke test of the setting (the call works and freed blocks are returned); the fragmentation it avoids on a real
training step is measured by benchmarks/peft_vs_trl.py --release_memory 1, not here."""

from __future__ import annotations

import sys

import pytest
import torch

from rlhf.engine import release_freed_memory


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_tensors_leave_rss():
    release_freed_memory(True)
    before = _rss_mib()
    # 2 MiB blocks, the size of one layer's activations on a 135M-shape step; each one written (resident)
    blocks = [torch.ones(512 * 1024) for _ in range(150)]
    held = _rss_mib()
    del blocks
    after = _rss_mib()
    assert held - before > 250  # ~300 MiB were resident
    assert after - before < 50  # and went back to the OS when freed
    release_freed_memory(False)  # a no-op
