"""Regression: training the tiny preset corrupted the heap inside ``backward()``.

The strided 1x1 shortcut conv of the tiny backbone (8 -> 16 channels, stride 2) on a
channels_last input took torch's oneDNN ``jit_1x1`` backward-weights kernel, which writes past
its workspace when the input has fewer than 16 channels (uxlfoundation/oneDNN#6035):
"free(): invalid next size", exit 134 / 139, on images above about 400 px wide. BasicBlock now
subsamples first and runs a stride-1 1x1 conv. The crashing cases run in a subprocess, so a
regression fails the test instead of killing pytest.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import torch
import torch.nn.functional as F

from nmr6d import synth
from nmr6d.corpus import builtin_corpus
from nmr6d.detector import BasicBlock

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-X", "faulthandler", "-c", textwrap.dedent(code)],
                          capture_output=True, text=True, env=env, timeout=timeout)


def test_strided_shortcut_is_the_strided_1x1_conv():
    torch.manual_seed(0)
    blk = BasicBlock(8, 16, 2).eval()
    x = torch.randn(2, 8, 11, 14)
    want = blk.short[1](F.conv2d(x, blk.short[0].weight, stride=2))
    got = blk.short(x[:, :, ::2, ::2])
    assert got.shape == want.shape == (2, 16, 6, 7)
    torch.testing.assert_close(got, want)
    assert blk(x).shape == (2, 16, 6, 7)
    assert set(blk.state_dict()) >= {"short.0.weight", "short.1.running_mean"}


def test_block_backward_channels_last_few_channels():
    run = _run("""
        import torch
        from nmr6d.detector import BasicBlock
        torch.set_num_threads(1)
        torch.manual_seed(0)
        blk = BasicBlock(8, 16, 2).to(memory_format=torch.channels_last)
        x = torch.randn(4, 8, 80, 216).contiguous(memory_format=torch.channels_last)
        blk(x.requires_grad_()).square().sum().backward()
        print("ok", bool(torch.isfinite(blk.short[0].weight.grad).all()))
    """)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split() == ["ok", "True"]


def test_tiny_train_step_on_synthetic_set(tmp_path):
    full = builtin_corpus()
    ids = (2, 20)
    data = synth.generate_dataset(tmp_path / "data", 1, 0, 0.15,
                                  models={i: full[i] for i in ids}, model_ids=ids,
                                  progress=False)
    run = _run(f"""
        from nmr6d.train import TrainConfig, train
        s = train(TrainConfig(data={str(data)!r}, out={str(tmp_path / "ck")!r}, model="tiny",
                              batch_size=1, epochs=1, max_steps=1, threads=1, progress=False))
        print("steps", s["steps"])
    """)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split()[-2:] == ["steps", "1"]
