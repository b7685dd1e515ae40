"""The malloc policy the measured runtime and calibration set (mural.anytime.heap)."""

from __future__ import annotations

import platform
from pathlib import Path

import pytest
from _tiny_runtime import build_tiny

import mural.anytime.heap as heap
import mural.anytime.runtime as runtime_module
from mural.anytime.runtime import AnytimeDetector, RuntimeOptions


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="mallopt is glibc's")
def test_glibc_accepts_every_setting() -> None:
    """Each mallopt must return 1: glibc silently keeps its default for a value it refuses
    (an mmap threshold above 32 MB, say), and the frame times would jitter as before."""
    assert heap._mallopt_all() is True
    assert heap.keep_freed_memory() is True
    assert heap.keep_freed_memory() is True  # idempotent


def test_measured_runtime_sets_the_policy_and_emulated_leaves_the_process_alone(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model, lat = build_tiny(tmp_path)
    calls: list[int] = []
    monkeypatch.setattr(runtime_module, "keep_freed_memory", lambda: calls.append(1) or True)
    AnytimeDetector(model, lat, RuntimeOptions(timing="emulated"))
    assert calls == []
    AnytimeDetector(model, lat, RuntimeOptions(timing="measured"))
    assert calls == [1]
