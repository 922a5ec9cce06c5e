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


# --- damaged files (issue 15): one clear error naming the file, the previous one offered ----
def _two_checkpoints(tmp_path):
    from torchrl_options.checkpoint import save_checkpoint

    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1, "weights": torch.arange(4096.0)})
    save_checkpoint(path, {"step": 2, "weights": torch.arange(4096.0) * 2})
    return path


def test_the_replaced_checkpoint_is_kept_as_prev(tmp_path):
    from torchrl_options.checkpoint import load_checkpoint, previous_checkpoint

    path = _two_checkpoints(tmp_path)
    assert load_checkpoint(path)["step"] == 2
    assert load_checkpoint(previous_checkpoint(path))["step"] == 1


def _flip_bytes(path, count=64):
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    for i in range(middle, middle + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "damage",
    ["flip", "truncate", "empty", "text"],
)
def test_a_damaged_checkpoint_raises_one_clear_error_naming_it_and_the_previous(tmp_path, damage):
    from torchrl_options.checkpoint import CheckpointError, load_checkpoint

    path = _two_checkpoints(tmp_path)
    if damage == "flip":
        _flip_bytes(path)
    elif damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError, match="checkpoint .*checkpoint.pt is damaged") as info:
        load_checkpoint(path)
    assert "checkpoint.pt.prev is intact" in str(info.value)
    assert "\n" not in str(info.value)


def test_a_missing_checkpoint_is_file_not_found(tmp_path):
    from torchrl_options.checkpoint import load_checkpoint

    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "nothing.pt")
