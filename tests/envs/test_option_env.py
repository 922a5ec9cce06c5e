"""Option primer and env transforms over real dm_control, batched with SerialEnv."""

import pytest
import torch
from torchrl.envs import DMControlEnv, SerialEnv, TransformedEnv

from torchrl_options.envs import make_option_env, make_option_env_transforms, make_option_primer


@pytest.fixture(autouse=True)
def _one_thread():
    # Closing a SerialEnv raises torch's thread count by its number of workers
    # (torchrl BatchedEnvBase.close); keep the suite at one thread per process.
    yield
    torch.set_num_threads(1)


def test_primer_declares_option_state_and_copies_root_to_next():
    env = make_option_env(SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")), 4, max_steps=3)
    spec = env.full_observation_spec["option"]
    assert spec.space.n == 4 and spec.dtype == torch.int64 and spec.shape == (2,)
    assert "option" in env.full_state_spec.keys()
    td = env.reset()
    assert td["option"].tolist() == [0, 0] and td["is_init"].all()
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (2, 5)
    td["option"] = torch.tensor([3, 1])  # what the policy writes as w_t
    td["action"] = env.action_spec.zero()
    out = env.step(td)
    assert out["next", "option"].tolist() == [3, 1]  # TensorDictPrimer._step copies root -> next
    assert not out["next", "is_init"].any()


def test_reset_of_one_env_resets_only_its_option():
    env = make_option_env(SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")), 4, max_steps=2)
    td = env.reset()
    td["option"] = torch.tensor([3, 2])
    td["action"] = env.action_spec.zero()
    _, td = env.step_and_maybe_reset(td)
    td["option"] = torch.tensor([3, 2])
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert td["option"].tolist() == [0, 2]
    assert td["is_init"].squeeze(-1).tolist() == [True, False]


def test_transforms_without_step_counter_and_bad_arguments():
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance"), make_option_env_transforms(["position", "velocity"], 2)
    )
    assert "step_count" not in env.reset().keys()
    with pytest.raises(ValueError, match="num_options must be an int >= 1"):
        make_option_primer(0)
    with pytest.raises(ValueError, match="observation_keys"):
        make_option_env_transforms([], 2)
    with pytest.raises(ValueError, match="max_steps"):
        make_option_env_transforms(["position"], 2, max_steps=0)
