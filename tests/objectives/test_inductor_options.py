"""The inductor options every compiled function of the package gets (C++ wrapper on a CPU).

``torch.compile`` is replaced by a recorder in the wiring tests: they check which kwargs reach
it, not inductor itself (the compiled-vs-eager tests of ``test_update_step.py``,
``test_compiled_policy.py`` and the recipe's compile tests run inductor with these options).
"""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torchrl.data import Bounded

from torchrl_options import _compile
from torchrl_options.modules import CompiledPolicy, make_option_agent
from torchrl_options.objectives import (
    UpdateStep,
    compile_kwargs,
    compile_unavailable_reason,
    default_inductor_options,
    with_inductor_options,
)
from torchrl_options.objectives._compile_passes import ReluBackwardAsSign

from .test_update_step import _sac


def test_default_options_give_cpu_modules_a_cpp_wrapper_only():
    assert default_inductor_options(nn.Linear(2, 2)) == {"cpp_wrapper": True}
    assert default_inductor_options(nn.Linear(2, 2, device="meta")) == {}
    assert default_inductor_options(nn.ReLU()) == {}  # no parameters: no device to go by


def test_with_inductor_options_adds_only_what_the_caller_left_unset():
    assert with_inductor_options({}, cpp_wrapper=True) == {"options": {"cpp_wrapper": True}}
    mine = {"options": {"cpp_wrapper": False}, "fullgraph": True}
    assert with_inductor_options(mine, cpp_wrapper=True) == mine
    merged = with_inductor_options({"options": {"max_autotune": True}}, cpp_wrapper=True)
    assert merged == {"options": {"max_autotune": True, "cpp_wrapper": True}}
    assert with_inductor_options({"backend": "aot_eager"}, cpp_wrapper=True) == {
        "backend": "aot_eager"
    }
    # torch.compile takes mode or options: the mode becomes the options it stands for
    kwargs = with_inductor_options({"mode": "max-autotune", "dynamic": False}, cpp_wrapper=True)
    assert "mode" not in kwargs and kwargs["dynamic"] is False
    assert kwargs["options"]["max_autotune"] is True and kwargs["options"]["cpp_wrapper"] is True
    # nothing to add: the caller's dict itself, mode and all
    assert with_inductor_options({"mode": "max-autotune"}) == {"mode": "max-autotune"}


def test_compile_kwargs_adds_the_modules_defaults_only_when_given_one():
    assert compile_kwargs(True) == {}
    assert compile_kwargs(True, module=nn.Linear(2, 2)) == {"options": {"cpp_wrapper": True}}
    assert compile_kwargs(False, module=nn.Linear(2, 2)) is None
    off = {"options": {"cpp_wrapper": False}}
    assert compile_kwargs(off, module=nn.Linear(2, 2)) == off


@pytest.fixture
def compile_calls(monkeypatch):
    """``torch.compile`` replaced by a recorder of its kwargs that returns the function."""
    calls = []

    def record(fn, **kwargs):
        calls.append(kwargs)
        return fn

    monkeypatch.setattr(torch, "compile", record)
    return calls


def test_update_step_compiles_with_the_cpp_wrapper_and_the_training_pass(compile_calls):
    loss = _sac()
    UpdateStep(loss, torch.optim.Adam(loss.parameters()), compile=True)
    (options,) = (call["options"] for call in compile_calls)
    assert options["cpp_wrapper"] is True
    assert isinstance(options["joint_custom_pre_pass"], ReluBackwardAsSign)
    loss = _sac()
    UpdateStep(
        loss,
        torch.optim.Adam(loss.parameters()),
        compile={"options": {"cpp_wrapper": False}},
        compile_mode="max-autotune",
    )
    options = compile_calls[-1]["options"]
    assert options["cpp_wrapper"] is False and options["max_autotune"] is True
    assert "mode" not in compile_calls[-1]


def test_compiled_policy_compiles_with_the_cpp_wrapper():
    agent = make_option_agent(5, Bounded(-1.0, 1.0, shape=(1,)), 2, num_cells=16)
    policy = CompiledPolicy(agent.policy)
    assert policy._compile_kwargs == {"options": {"cpp_wrapper": True}}
    off = CompiledPolicy(agent.policy, compile={"options": {"cpp_wrapper": False}})
    assert off._compile_kwargs == {"options": {"cpp_wrapper": False}}
    assert CompiledPolicy(agent.policy, compile={"backend": "eager"})._compile_kwargs == {
        "backend": "eager"
    }


def test_compile_unavailable_reason_names_what_is_missing(monkeypatch, tmp_path):
    from torch._inductor import config as inductor_config

    assert compile_unavailable_reason("cpu") is None  # g++ and Python.h are on this machine
    assert compile_unavailable_reason("mps") == "inductor's support for mps devices is partial"
    with inductor_config.patch({"cpp.cxx": ("no-such-c++-compiler",)}):
        assert compile_unavailable_reason("cpu").startswith("no C++ compiler")
    get_path = _compile.sysconfig.get_path
    monkeypatch.setattr(  # an interpreter without its headers (no python3-dev)
        _compile.sysconfig,
        "get_path",
        lambda name, *a, **k: str(tmp_path) if name == "include" else get_path(name, *a, **k),
    )
    monkeypatch.setattr(_compile.sys, "platform", "linux")
    assert compile_unavailable_reason("cpu") == (
        f"no Python.h in {tmp_path} to build the compiled kernels: install Python's headers "
        "(e.g. apt install python3-dev)"
    )


def test_compile_unavailable_reason_on_cuda_checks_what_triton_needs(monkeypatch):
    # This machine has no GPU: the CUDA queries are replaced, each by the case it stands for.
    import torch.utils._triton as triton_utils

    assert compile_unavailable_reason("cuda") == "no CUDA device is available"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(triton_utils, "has_triton_package", lambda: False)
    assert compile_unavailable_reason("cuda").startswith("no Triton")
    monkeypatch.setattr(triton_utils, "has_triton_package", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (6, 1))
    assert "compute capability 7.0 or newer, this one is 6.1" in compile_unavailable_reason("cuda")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
    assert compile_unavailable_reason("cuda:0") is None  # gcc and Python.h are on this machine
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(_compile.shutil, "which", lambda name: None)
    assert compile_unavailable_reason("cuda").startswith("no C compiler for Triton's launcher")
