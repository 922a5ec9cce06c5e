"""Atomic checkpoints: weights_only round trip, RNG states, and a kill mid-write."""

import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_options.checkpoint import (
    get_rng_states,
    load_checkpoint,
    save_checkpoint,
    set_rng_states,
    to_weights_only,
)


def test_round_trip_with_tensordict_numpy_and_nested_values(tmp_path):
    state = {
        "model": {"w": torch.randn(3, 2)},
        "buffer": TensorDict({"obs": torch.ones(4, 2), ("next", "reward"): torch.zeros(4, 1)}, [4]),
        "np": np.arange(3),
        "scalar": np.float32(1.5),
        "nested": [1, (2, "x"), None],
    }
    path = save_checkpoint(tmp_path / "sub" / "ckpt.pt", state)
    loaded = load_checkpoint(path)
    torch.testing.assert_close(loaded["model"]["w"], state["model"]["w"])
    torch.testing.assert_close(loaded["buffer"]["next"]["reward"], torch.zeros(4, 1))
    torch.testing.assert_close(loaded["np"], torch.arange(3))
    assert loaded["scalar"] == 1.5 and loaded["nested"] == [1, (2, "x"), None]
    # no temporary files left behind
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt.pt"]


def test_unsupported_objects_fail_at_save_time_naming_the_type(tmp_path):
    with pytest.raises(TypeError, match="object"):
        to_weights_only({"bad": object()})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "c.pt", {"bad": object()})
    assert not (tmp_path / "c.pt").exists()


def test_rng_states_restore_all_three_generators(tmp_path):
    save_checkpoint(tmp_path / "rng.pt", {"rng": get_rng_states()})
    first = (random.random(), float(np.random.rand()), torch.rand(1).item())
    set_rng_states(load_checkpoint(tmp_path / "rng.pt")["rng"])
    assert (random.random(), float(np.random.rand()), torch.rand(1).item()) == first


def test_kill_during_write_leaves_previous_checkpoint_loadable(tmp_path):
    target = tmp_path / "ckpt.pt"
    save_checkpoint(target, {"version": 0, "blob": torch.zeros(10)})
    # A child rewrites a large checkpoint in a loop; we SIGKILL it mid-way (real process, real kill).
    script = textwrap.dedent(
        f"""
        import torch
        from torchrl_options.checkpoint import save_checkpoint
        print("ready", flush=True)
        i = 1
        while True:
            save_checkpoint({str(target)!r}, {{"version": i, "blob": torch.randn(4_000_000)}})
            i += 1
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    assert child.stdout.readline().strip() == b"ready"
    time.sleep(1.5)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    loaded = load_checkpoint(target)
    assert isinstance(loaded["version"], int)
    assert loaded["blob"].numel() in (10, 4_000_000)


def test_replay_buffer_state_round_trips_through_a_checkpoint(tmp_path):
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    buffer.extend(TensorDict({"obs": torch.randn(4, 2), ("next", "reward"): torch.ones(4, 1)}, [4]))
    save_checkpoint(tmp_path / "rb.pt", {"buffer": buffer.state_dict()})
    restored = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    restored.load_state_dict(load_checkpoint(tmp_path / "rb.pt")["buffer"])
    assert len(restored) == 4
    torch.testing.assert_close(restored[:4]["obs"], buffer[:4]["obs"])
    torch.testing.assert_close(restored[:4]["next", "reward"], buffer[:4]["next", "reward"])
