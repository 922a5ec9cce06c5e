"""Graph passes for the compiled update step (``torch.compile``'s inductor backend).

:class:`ReluBackwardAsSign` works around a CPU code-generation cost, measured here: inductor
decomposes the backward of ``relu`` into ``where(relu_out <= 0, 0, grad)`` and AOTAutograd's
partitioner saves the ``bool`` mask ``relu_out <= 0`` for the backward (one byte per element,
the cheapest tensor to keep). On an AVX2 CPU the vectorised store of a ``bool`` mask goes
through ATen's generic ``VecMask<float, 1>::store(bool*)`` path: a standalone C++ loop of it
over 32 768 floats takes ~400 us against ~12 us for a scalar loop (torch 2.13, gcc 12), so a
compiled ``relu`` layer of width 128, batch 128 and two ensemble members spends ~0.4 ms
writing its mask, more than its matmul. Rewriting the backward to ``grad * sign(relu_out)``
leaves no ``bool`` tensor to save (``relu_out`` is saved anyway for the next layer's weight
gradient), and it is the same gradient wherever ``grad`` is finite.
"""

from __future__ import annotations

import logging

import torch
from torch import fx
from torch._inductor.custom_graph_pass import CustomGraphPass, get_hash_for_files

logger = logging.getLogger(__name__)

__all__ = ["ReluBackwardAsSign"]

_aten = torch.ops.aten
_ALIASES = (_aten.alias.default, _aten.detach.default)


def _source(node: object) -> object:
    """``node`` with ``alias`` / ``detach`` views peeled off."""
    while isinstance(node, fx.Node) and node.op == "call_function" and node.target in _ALIASES:
        node = node.args[0]
    return node


def _is_cpu_relu(node: object) -> bool:
    node = _source(node)
    if not (
        isinstance(node, fx.Node)
        and node.op == "call_function"
        and node.target is _aten.relu.default
    ):
        return False
    value = node.meta.get("val")
    return isinstance(value, torch.Tensor) and value.device.type == "cpu"


def _is_zero(value: object) -> bool:
    if isinstance(value, fx.Node):
        return value.target is _aten.scalar_tensor.default and value.args[0] == 0
    return isinstance(value, (int, float)) and value == 0


def _match_relu_backward(node: fx.Node) -> tuple[object, fx.Node, fx.Node | None] | None:
    """``(grad, relu_out, mask)`` when ``node`` is the backward of a CPU ``relu``, else ``None``."""
    if node.op != "call_function":
        return None
    if node.target is _aten.where.self:
        mask, zero, grad = node.args
        if (
            isinstance(mask, fx.Node)
            and mask.target is _aten.le.Scalar
            and mask.args[1] == 0
            and _is_zero(zero)
            and _is_cpu_relu(mask.args[0])
        ):
            return grad, mask.args[0], mask
    elif node.target is _aten.threshold_backward.default:
        grad, relu_out, threshold = node.args
        if threshold == 0 and _is_cpu_relu(relu_out):
            return grad, relu_out, None
    return None


class ReluBackwardAsSign(CustomGraphPass):
    """Inductor joint-graph pass: the backward of a CPU ``relu`` as ``grad * sign(relu_out)``.

    Rewrites ``where(relu_out <= 0, 0, grad)`` (inductor's decomposition of
    ``threshold_backward``) and any remaining ``threshold_backward(grad, relu_out, 0)`` so that
    no ``bool`` mask is saved between the forward and the backward graphs (see the module
    docstring for the measured cost). ``relu_out >= 0``, so ``sign(relu_out)`` is 1 where the
    unit is active and 0 where it is not: the gradient is the same wherever ``grad`` is finite
    (a non-finite ``grad`` at an inactive unit gives ``nan`` instead of 0; update steps skip
    non-finite gradients anyway). Tensors on other devices are left alone.

    Installed by :func:`~torchrl_options.objectives.update_step.compile_loss_function` as
    inductor's ``joint_custom_pre_pass``; ``uuid`` keys the FX-graph cache.

    Examples:
        >>> import torch
        >>> from torch._inductor.decomposition import select_decomp_table
        >>> from torch.fx.experimental.proxy_tensor import make_fx
        >>> from torchrl_options.objectives._compile_passes import ReluBackwardAsSign
        >>> def relu_backward(x, grad):  # as inductor's joint graph holds it
        ...     return torch.ops.aten.threshold_backward(grad, torch.relu(x), 0)
        >>> x, grad = torch.tensor([-1.0, 0.0, 2.0]), torch.ones(3)
        >>> gm = make_fx(relu_backward, decomposition_table=select_decomp_table())(x, grad)
        >>> ReluBackwardAsSign()(gm.graph)
        >>> sorted(str(n.target) for n in gm.graph.nodes if n.op == "call_function")
        ['aten.mul.Tensor', 'aten.relu.default', 'aten.sign.default']
        >>> _ = gm.recompile()
        >>> gm(x, grad)
        tensor([0., 0., 1.])

        ``UpdateStep(..., compile=True)`` and ``MetaExperienceReplay(..., compile=True)`` pass it
        to ``torch.compile`` themselves (:func:`~torchrl_options.objectives.update_step.with_training_passes`).
    """

    def __call__(self, graph: fx.Graph) -> None:
        rewritten = 0
        for node in list(graph.nodes):
            match = _match_relu_backward(node)
            if match is None:
                continue
            grad, relu_out, mask = match
            with graph.inserting_before(node):
                sign = graph.call_function(_aten.sign.default, (relu_out,))
                product = graph.call_function(_aten.mul.Tensor, (grad, sign))
            sign.meta.update(relu_out.meta)
            product.meta.update(node.meta)
            zero = node.args[1] if mask is not None else None
            node.replace_all_uses_with(product)
            graph.erase_node(node)
            # the bool mask and where's zero, if nothing else reads them
            for unused in (mask, zero):
                if isinstance(unused, fx.Node) and not unused.users:
                    graph.erase_node(unused)
            rewritten += 1
        if rewritten:
            logger.debug("ReluBackwardAsSign: rewrote %d relu backward(s)", rewritten)

    def uuid(self) -> bytes:
        return get_hash_for_files((__file__,))
