"""FastWriteModule: the direct path gives TensorDictModule's results; other calls defer to it."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, set_skip_existing
from torch import nn

from torchrl_options.modules._tdmodule import FastWriteModule


class _TwoOut(nn.Module):
    def forward(self, x, y):
        return x + y, x * y


def _td():
    return TensorDict({"x": torch.randn(4, 3), ("nested", "y"): torch.randn(4, 3)}, batch_size=[4])


@pytest.mark.parametrize("cls", [FastWriteModule, TensorDictModule])
def test_direct_path_matches_tensordict_module(cls):
    td = _td()
    ours = FastWriteModule(_TwoOut(), in_keys=["x", ("nested", "y")], out_keys=["s", ("out", "p")])
    ref = cls(_TwoOut(), in_keys=["x", ("nested", "y")], out_keys=["s", ("out", "p")])
    out, expected = ours(td.clone()), ref(td.clone())
    assert set(out.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        torch.testing.assert_close(out[key], expected[key])
    result = ours(td)
    assert result is td  # in place, like TensorDictModule
    torch.testing.assert_close(td["out", "p"], td["x"] * td["nested", "y"])


def test_placeholder_out_key_is_not_written():
    module = FastWriteModule(_TwoOut(), in_keys=["x", ("nested", "y")], out_keys=["_", "p"])
    out = module(_td())
    assert "_" not in out.keys() and "p" in out.keys()


def test_keyword_call_and_tensordict_out_go_through_tensordict_module():
    module = FastWriteModule(nn.Linear(3, 2), in_keys=["x"], out_keys=["y"])
    x = torch.randn(4, 3)
    torch.testing.assert_close(module(x=x), module.module(x))
    out = TensorDict(batch_size=[4])
    result = module(TensorDict(x=x, batch_size=[4]), tensordict_out=out)
    assert result is out and set(out.keys()) == {"y"}


def test_missing_input_raises_tensordict_module_error():
    module = FastWriteModule(nn.Linear(3, 2), in_keys=["missing"], out_keys=["y"])
    with pytest.raises(KeyError, match="missing"):
        module(_td())


def test_module_error_is_raised_with_keys_in_the_chain():
    module = FastWriteModule(nn.Linear(5, 2), in_keys=["x"], out_keys=["y"])  # x is 3 wide
    with pytest.raises(RuntimeError) as info:
        module(_td())
    assert "in_keys=['x']" in str(info.value.__cause__)


def test_skip_existing_is_honoured():
    calls = []

    class Counting(nn.Module):
        def forward(self, x):
            calls.append(1)
            return x + 1

    module = FastWriteModule(Counting(), in_keys=["x"], out_keys=["y"])
    td = _td().set("y", torch.zeros(4, 3))
    with set_skip_existing(True):
        module(td)
    assert not calls and (td["y"] == 0).all()
    module(td)
    assert calls == [1]


def test_forward_hooks_and_select_out_keys_still_apply():
    module = FastWriteModule(_TwoOut(), in_keys=["x", ("nested", "y")], out_keys=["s", "p"])
    seen = []
    module.register_forward_hook(lambda mod, args, out: seen.append(set(out.keys())))
    module.select_out_keys("s")
    out = module(_td())
    assert seen and "s" in out.keys()
    assert "p" not in out.keys()


def test_not_inplace_returns_a_new_tensordict_like_the_parent():
    module = FastWriteModule(nn.Linear(3, 2), in_keys=["x"], out_keys=["y"], inplace=False)
    td = _td()
    out = module(td)
    assert out is not td and set(out.keys()) == {"y"} and "y" not in td.keys()


def test_mapping_and_empty_outputs_are_handled_like_tensordict_module():
    class DictOut(nn.Module):
        def forward(self, x):
            return {"b": x * 2, ("n", "a"): x + 1}

    td = _td()
    for cls in (FastWriteModule, TensorDictModule):
        out = cls(DictOut(), in_keys=["x"], out_keys=[("n", "a"), "b"])(td.clone())
        torch.testing.assert_close(out["n", "a"], td["x"] + 1)
        torch.testing.assert_close(out["b"], td["x"] * 2)

    class Nothing(nn.Module):
        def forward(self, x):
            return None

    assert set(FastWriteModule(Nothing(), in_keys=["x"], out_keys=[])(td.clone()).keys()) == {
        "x",
        "nested",
    }
