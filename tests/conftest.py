"""Shared pytest configuration.

Rendering uses EGL offscreen (DESIGN.md §7); torch uses one thread so that tests on the
2-core CI machine do not oversubscribe the CPU.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_everything():
    torch.manual_seed(0)
    yield
    # Closing a batched env raises torch's thread count (torchrl BatchedEnvBase.close): reset it.
    torch.set_num_threads(1)
