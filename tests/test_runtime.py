"""Process-wide runtime settings."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from surgcalib import runtime

#: training steps of a small refiner in a fresh interpreter; prints the minor page faults per step
_STEPS = """
import resource, sys
import torch
from surgcalib.perception.tipnet import TipRefiner, TipRefinerConfig
from surgcalib.runtime import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
torch.set_num_threads(1)
net = TipRefiner(TipRefinerConfig(crop_size=64))
opt = torch.optim.AdamW(net.parameters())
x = torch.rand(8, 4, 64, 64)
def step():
    heat, off = net(x)
    (heat.mean() + off.mean()).backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
for _ in range(4):  # the heap settles over the first steps
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 8)
"""


def _faults_per_step(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _STEPS, mode], capture_output=True, text=True, check=True, timeout=300)
    return float(out.stdout.strip().splitlines()[-1])


def test_a_training_step_reuses_freed_memory_instead_of_faulting_in_fresh_pages():
    """Without it, glibc maps and unmaps the step's large activations every time, and the kernel faults
    in (zero-fills) their pages anew; with it, the steps after the first few reuse them. (After two
    steps the heap had not settled: beside other tests a CI run saw 960 faults a step kept against
    4952 plain; after four, 0-96 against 6200-11000 in eight runs two at a time.)"""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc: nothing to change (the next test checks that it then does nothing)")
    plain, kept = _faults_per_step("plain"), _faults_per_step("retain")
    assert plain > 1000 and kept < 0.1 * plain


def test_retain_freed_memory_does_nothing_without_glibc(monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    assert runtime.retain_freed_memory() is False
