"""The memory bound every hostile-input test runs under (tests/conftest.py, ``_hostile_memory_bound``) applies:
allocating past it fails the test with MemoryError, in this process and in the children it starts."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest


def test_the_bound_is_set(_hostile_memory_bound):
    import resource

    assert _hostile_memory_bound is not None
    assert resource.getrlimit(resource.RLIMIT_DATA)[0] == _hostile_memory_bound


def test_allocating_past_the_bound_is_a_memory_error_not_an_exhausted_machine(_hostile_memory_bound):
    from conftest import HOSTILE_MEMORY_MB

    with pytest.raises(MemoryError):
        np.ones((HOSTILE_MEMORY_MB + 512) * 2**20, dtype=np.uint8)
    with pytest.raises(MemoryError):
        b"\0" * ((HOSTILE_MEMORY_MB + 512) * 2**20)
    np.ones(64 * 2**20, dtype=np.uint8)  # what a case may use is still there


def test_a_child_process_inherits_the_bound(_hostile_memory_bound):
    """The same absolute limit: a child may hold what the test process holds plus its headroom, not more."""
    r = subprocess.run([sys.executable, "-c", f"b = bytearray({_hostile_memory_bound + 2**28})"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "MemoryError" in r.stderr, (r.returncode, r.stderr[-300:])


def test_with_torch_loaded_a_bounded_test_still_runs_torch():
    import torch

    assert float(torch.ones(1000, 1000).sum()) == 1e6
    with pytest.raises(RuntimeError, match="allocate|memory"):
        from conftest import HOSTILE_MEMORY_MB

        torch.empty((HOSTILE_MEMORY_MB + 512) * 2**20, dtype=torch.uint8).fill_(1)
