"""A shipped feature graph's weights back in its PyTorch architecture, to fine-tune or adapt a
model whose training checkpoint is gone.

The export folds each batch norm into the convolution before it, so the graph holds one weight
and one bias per convolution. They are loaded in the order the network calls its convolutions
(the order the exporter traced them; a convolution called on several scales, like MS-AFF's
shared stem, appears once per call and must hold the same weights each time). Each batch norm
becomes the identity with the folded bias (weight 1, running mean 0, running variance
1 - eps), so the network in eval mode computes what the graph computes; fine-tuning then keeps
the batch norms' statistics frozen (``freeze_batch_norm``), since they are no longer the
statistics of any data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn


def _graph_values(path: Path) -> tuple[list, dict[str, np.ndarray]]:
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:  # shared weights reach their Conv nodes through Identity nodes
        if node.op_type == "Identity" and node.input[0] in values:
            values[node.output[0]] = values[node.input[0]]
        elif node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attr.t)
    return [n for n in graph.node if n.op_type == "Conv"], values


def _following_batch_norm(model: nn.Module) -> dict[nn.Conv2d, nn.BatchNorm2d]:
    """Each convolution directly followed by a batch norm in its Sequential."""
    out: dict[nn.Conv2d, nn.BatchNorm2d] = {}
    for seq in model.modules():
        if isinstance(seq, nn.Sequential):
            children = list(seq)
            for a, b in zip(children, children[1:]):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    out[a] = b
    return out


def _call_order(model: nn.Module, multiple: int) -> list[nn.Conv2d]:
    order: list[nn.Conv2d] = []
    hooks = [
        m.register_forward_hook(lambda mod, _i, _o: order.append(mod))
        for m in model.modules()
        if isinstance(m, nn.Conv2d)
    ]
    try:
        with torch.no_grad():
            model.eval()(torch.zeros(1, 1, 8 * multiple, 8 * multiple))
    finally:
        for h in hooks:
            h.remove()
    return order


@torch.no_grad()
def load_feature_graph(model: nn.Module, path: str | Path) -> None:
    """Load the folded weights of the exported feature graph at ``path`` into ``model`` (its
    architecture); raises ValueError where graph and architecture disagree."""
    path = Path(path)
    convs, values = _graph_values(path)
    order = _call_order(model, getattr(model, "multiple", 8))
    if len(order) != len(convs):
        raise ValueError(f"{path.name} has {len(convs)} convolutions, the architecture calls {len(order)}")
    bn_of = _following_batch_norm(model)
    seen: dict[nn.Conv2d, tuple[np.ndarray, np.ndarray | None]] = {}
    for i, (mod, node) in enumerate(zip(order, convs)):
        w = values[node.input[1]]
        b = values[node.input[2]] if len(node.input) > 2 and node.input[2] else None
        if tuple(w.shape) != tuple(mod.weight.shape):
            raise ValueError(f"convolution {i}: graph weight {w.shape}, architecture {tuple(mod.weight.shape)}")
        if mod in seen:
            w0, b0 = seen[mod]
            same_b = (b is None and b0 is None) or (b is not None and b0 is not None and np.allclose(b, b0))
            if not (np.allclose(w, w0) and same_b):
                raise ValueError(f"convolution {i} is called again with other weights than its first call")
            continue
        seen[mod] = (w, b)
        mod.weight.copy_(torch.from_numpy(np.array(w)))
        bn = bn_of.get(mod)
        if bn is not None:
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(np.array(b)) if b is not None else torch.zeros_like(bn.bias))
            if bn.running_mean is None or bn.running_var is None:
                raise ValueError(f"convolution {i}: its batch norm tracks no running statistics")
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        elif b is not None:
            if mod.bias is None:
                if np.abs(b).max() > 0:
                    raise ValueError(f"convolution {i} has a bias in the graph and none in the architecture")
            else:
                mod.bias.copy_(torch.from_numpy(np.array(b)))


def freeze_batch_norm(model: nn.Module) -> None:
    """Batch norms in eval mode (running statistics used and kept), the rest as it is; call
    after ``model.train()``."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
