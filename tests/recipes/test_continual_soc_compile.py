"""The recipe's ``compile.*`` keys: validated up front, and they reach the updaters.

Compiling takes a minute per graph on this CPU, so these tests check the wiring (what is
compiled, which configs are refused); ``tests/objectives/test_update_step.py`` checks that a
compiled step gives the eager step's results.
"""

from __future__ import annotations

import logging

import pytest
from omegaconf import OmegaConf
from torch._inductor import config as inductor_config

from tests.recipes.test_continual_soc import RECIPES
from tests.recipes.test_continual_soc_device import TINY, _compose

NO_COMPILER = {"cpp.cxx": ("no-such-c++-compiler",)}  # inductor's search list: none exists


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["compile.compile=maybe"], "compile.compile must be true, false or auto, got 'maybe'"),
        (["compile.compile=1"], "compile.compile must be true, false or auto, got 1"),
        (["compile.cudagraphs=yes"], "compile.cudagraphs must be true or false, got 'yes'"),
        (["compile.compile_mode=fastest"], "compile.compile_mode must be one of"),
        (["compile.cudagraphs=true"], "compile.cudagraphs=true needs device=cuda"),
        (
            ["compile.cudagraphs=true", "algo=sac_mer", "device=cpu"],
            "compile.cudagraphs=true needs device=cuda and a plain algo",
        ),
    ],
)
def test_bad_compile_config_is_refused(schema, overrides, match):
    with pytest.raises(schema.ConfigError, match=match):
        schema.validate_config(_compose([*TINY, *overrides]))


def _agent(u, schema, cfg):
    schema.validate_config(cfg)
    env = u.make_env(cfg, seed=0)
    try:
        return u.make_agent(cfg, env)
    finally:
        env.close()


# auto compiles on this machine: it has g++ and Python.h (the refusal test below needs them too)
@pytest.mark.parametrize("algo", ["sac", "soc_moe_mer"])
@pytest.mark.parametrize("value, compiled", [("false", False), ("true", True), ("auto", True)])
def test_compile_key_reaches_the_updater(utils, schema, algo, value, compiled):
    u = utils
    cfg = _compose([f"algo={algo}", f"compile.compile={value}", *TINY])
    agent = _agent(u, schema, cfg)
    buffer = u.make_replay_buffer(cfg)
    updater = u.make_updater(cfg, agent.loss, buffer, u.make_target_updater(cfg, agent.loss))
    if schema.uses_mer(algo):
        call = updater.mer._loss_call
        assert (call is not agent.loss) == compiled
    else:
        call = updater.step._step
        assert hasattr(call, "_torchdynamo_orig_callable") == compiled


@pytest.mark.parametrize("value, compiled", [("false", False), ("true", True), ("auto", True)])
def test_compile_key_compiles_the_collection_policy(utils, schema, value, compiled):
    from torchrl_options.modules import CompiledPolicy

    u = utils
    cfg = _compose(["algo=soc_moe", f"compile.compile={value}", *TINY])
    agent = _agent(u, schema, cfg)
    policy = u.rollout_policy(cfg, agent.policy)
    # compiled: one CompiledPolicy for collection and evaluation (dynamo compiles at the first
    # call, so this test does not pay the compilation); eager: the policy itself
    assert isinstance(policy, CompiledPolicy) == compiled
    assert (policy is agent.policy) == (not compiled)
    if compiled:
        assert policy.policy is agent.policy
        assert policy._compile_kwargs == {"options": {"cpp_wrapper": True}}  # CPU: C++ wrapper
    collector = u.make_collector(cfg, policy, start_frames=0, total_frames=100)
    try:
        assert not collector.compiled_policy  # not torchrl's compile_policy: see rollout_policy
        assert collector._wrapped_policy is policy
    finally:
        collector.shutdown()


def test_worker_processes_get_the_policy_itself_compiled_by_torchrl(utils, schema):
    # a MultiSyncCollector's workers compile the plain policy themselves (torchrl's
    # compile_policy, dynamo at their first call); only this process runs the CompiledPolicy
    u = utils
    cfg = _compose(["algo=soc_moe", "compile.compile=true", "collector.num_workers=2", *TINY])
    agent = _agent(u, schema, cfg)
    policy = u.rollout_policy(cfg, agent.policy)
    collector = u.make_collector(cfg, policy, start_frames=0, total_frames=100)
    try:
        assert collector.compiled_policy
        assert collector.policy is agent.policy
        # the workers compile with the options of this process's CompiledPolicy
        assert collector.compiled_policy_kwargs == policy._compile_kwargs
    finally:
        collector.shutdown()


def test_compiling_on_a_cpu_without_a_cpp_compiler_is_refused_up_front(schema):
    # the config check says so before training, instead of the first update failing after the
    # random frames
    with inductor_config.patch(NO_COMPILER):
        with pytest.raises(schema.ConfigError, match="no C\\+\\+ compiler.*compile.compile=false"):
            schema.validate_config(_compose([*TINY, "compile.compile=true", "device=cpu"]))
        schema.validate_config(_compose([*TINY, "compile.compile=false"]))  # eager needs none
    schema.validate_config(_compose([*TINY, "compile.compile=true"]))  # g++ is on this machine


def test_the_default_is_auto(schema):
    yaml = OmegaConf.load(RECIPES / "config" / "continual_soc.yaml")
    assert yaml.compile.compile == "auto"


def test_auto_compiles_where_inductor_can_and_runs_eager_with_a_warning_elsewhere(schema, caplog):
    cfg = schema.validate_config(_compose(["algo=sac", "compile.compile=auto", *TINY]))
    assert schema.compiles(cfg)  # g++ and Python.h are on this machine
    with inductor_config.patch(NO_COMPILER):
        with caplog.at_level(logging.WARNING, logger="continual_soc_schema"):
            cfg = schema.validate_config(_compose(["algo=sac", "compile.compile=auto", *TINY]))
        assert not schema.compiles(cfg)
    (record,) = [r for r in caplog.records if "compile.compile=auto" in r.getMessage()]
    assert "running eager: no C++ compiler" in record.getMessage()
    assert schema.compiles(_compose(["compile.compile=true"]))
    assert not schema.compiles(_compose(["compile.compile=false"]))


@pytest.mark.parametrize("value, resets", [("true", True), ("auto", True), ("false", False)])
def test_each_compiled_job_starts_from_a_fresh_dynamo_state(
    recipe, monkeypatch, tmp_path, value, resets
):
    # A multirun's jobs share one process under hydra's basic launcher; without the reset each
    # job added its loss graph to the previous jobs' (4 jobs: 4 cache entries on TorchRL's
    # LossModule forward), and past dynamo's recompile limit the next jobs would run eager.
    calls = []
    monkeypatch.setattr(recipe.torch._dynamo, "reset", lambda: calls.append("reset"))
    monkeypatch.setattr(recipe, "train", lambda cfg, run_dir: calls.append("train"))
    recipe.main(_compose([*TINY, f"compile.compile={value}", f"run_dir={tmp_path}"]))
    assert calls == (["reset", "train"] if resets else ["train"])


def test_a_run_where_auto_cannot_compile_trains_eager_and_says_so_in_its_results(recipe, tmp_path):
    cfg = _compose(
        ["algo=sac", "compile.compile=auto", "logger.backend=none", f"run_dir={tmp_path}", *TINY]
    )
    with inductor_config.patch(NO_COMPILER):
        results = recipe.train(recipe.validate_config(cfg), tmp_path)
    assert results["compiled"] is False and results["config"]["compile"]["compile"] == "auto"
