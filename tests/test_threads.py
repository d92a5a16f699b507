"""The thread governor: torch's thread count from the cores other processes leave free."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

from uniffield import threads
from uniffield.errors import ConfigError


def test_configure_threads_settings():
    before = torch.get_num_threads()
    try:
        assert threads.configure_threads(1) is None
        assert torch.get_num_threads() == 1
        assert threads.tick() == 1  # no governor: torch's count
        gov = threads.configure_threads("auto")
        assert isinstance(gov, threads.ThreadGovernor)
        assert 1 <= threads.tick() <= threads.available_cores()
        assert threads.configure_threads(None) is None
        for bad in (0, -2, 1.5, "many", True):
            with pytest.raises(ConfigError, match="threads"):
                threads.configure_threads(bad)
    finally:
        threads.configure_threads(None)
        torch.set_num_threads(before)


def test_governor_leaves_a_busy_core_to_its_process():
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        gov = threads.ThreadGovernor(interval_s=0.2, apply=False)
        time.sleep(0.3)
        gov.update()
    finally:
        spin.kill()
        spin.wait()
    # the spinning child uses about one core (other load on the machine can only add to it)
    assert gov.others_busy >= 0.7
    assert gov.threads <= max(1, gov.max_threads - 1)


def test_governor_does_not_count_its_own_process():
    gov = threads.ThreadGovernor(interval_s=0.2, apply=False)
    x = torch.rand(600, 600)
    t0 = time.perf_counter()
    before = gov.others_busy
    while time.perf_counter() - t0 < 0.5:  # this process keeps a core busy
        x = (x @ x).clamp_(-1, 1)
    gov.update()
    # what this process used is not "others": at most the machine's other load plus noise
    assert gov.others_busy < before + 0.5
    with pytest.raises(ConfigError, match="interval_s"):
        threads.ThreadGovernor(interval_s=0)


def test_tune_allocator_switch(monkeypatch):
    monkeypatch.setenv("UNIFFIELD_MALLOC", "default")
    assert threads.tune_allocator() is False
    monkeypatch.delenv("UNIFFIELD_MALLOC")
    import ctypes.util

    # on glibc (this project's Linux machines) the settings are accepted
    if ctypes.util.find_library("c") and "glibc" in " ".join(__import__("platform").libc_ver()):
        assert threads.tune_allocator() is True
