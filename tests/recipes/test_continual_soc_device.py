"""``device=`` of recipes/continual_soc.py places the learner, not only the env: loss and policy
parameters and buffers, the replay storage, the collector's policy / env / storing devices and
therefore every collected and sampled batch sit on ``cfg.device``."""

from __future__ import annotations

import pytest
import torch

from tests.recipes.test_continual_soc import _compose

TINY = [
    "env.tasks=[cartpole-balance,cartpole-swingup]",
    "env.frames_per_task=100",
    "env.max_episode_steps=25",
    "collector.frames_per_batch=50",
    "optim.batch_size=32",
    "model.num_cells=32",
    "model.num_experts=4",
    "model.expert_hidden=16",
    "continual.memory_size=1000",
]


def _off_device(named_tensors, device: torch.device) -> list[str]:
    return [f"{name}@{t.device}" for name, t in named_tensors if t.device != device]


def _leaves_off_device(td, device: torch.device) -> list[str]:
    return [
        f"{key}@{value.device}"
        for key, value in td.items(True, True)
        if isinstance(value, torch.Tensor) and value.device != device
    ]


@pytest.mark.parametrize(
    "algo, extra",
    [("sac", []), ("soc_moe_mer", []), ("soc_moe", ["modular=true"])],
    ids=["sac", "soc_moe_mer", "soc_moe-modular"],
)
def test_builders_put_the_learner_on_cfg_device(utils, schema, algo, extra):
    u = utils
    cfg = _compose([f"algo={algo}", "device=cpu", *TINY, *extra])
    schema.validate_config(cfg)
    device = torch.device(cfg.device)

    env = u.make_env(cfg, seed=0)
    agent = u.make_agent(cfg, env)
    for module in (agent.loss, agent.policy):
        assert not _off_device(module.named_parameters(), device)
        assert not _off_device(module.named_buffers(), device)
    # the collector's policy acts with the very tensors the loss trains
    trained = {p.data_ptr() for p in agent.loss.parameters()}
    assert {p.data_ptr() for p in agent.policy.parameters()} <= trained

    buffer = u.make_replay_buffer(cfg)
    assert buffer.storage.device == device

    collector = u.make_collector(cfg, agent.policy, start_frames=0, total_frames=100)
    try:
        devices = {
            "policy_device": collector.policy_device,
            "env_device": collector.env_device,
            "storing_device": collector.storing_device,
        }
        assert devices == dict.fromkeys(devices, device), devices
        assert collector.policy is agent.policy  # already on its device: no copy to sync
        data = next(iter(collector))
    finally:
        collector.shutdown()
    assert not _leaves_off_device(data, device)

    buffer.extend(data.reshape(-1))
    batch = buffer.sample()
    assert not _leaves_off_device(batch, device)
    updater = u.make_updater(cfg, agent.loss, buffer, u.make_target_updater(cfg, agent.loss))
    logs = next(updater.updates(data.reshape(-1), 1))
    assert not _off_device(logs.items(), device)


def test_replay_storage_follows_cfg_device(utils):
    # a device other than the storage's default ("cpu") shows that cfg.device reaches it
    u = utils
    for algo in ("sac", "sac_mer"):
        buffer = u.make_replay_buffer(_compose([f"algo={algo}", "device=meta", *TINY]))
        assert buffer.storage.device == torch.device("meta"), algo


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize(
    "device, message",
    [
        ("cuda", "device=cuda but CUDA is not available"),
        ("cuda:1", "device=cuda:1 but CUDA is not available"),
        ("nonsense", "device='nonsense' is not a torch device"),
    ],
)
def test_unavailable_device_is_a_config_error(schema, device, message):
    with pytest.raises(schema.ConfigError) as info:
        schema.validate_config(_compose([f"device={device}"]))
    assert message in str(info.value) and "\n" not in str(info.value)
