"""A shipped feature graph's folded weights loaded back into PyTorch, for fine-tuning."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

from training import models  # noqa: E402
from training.export import NormalisedFeatures, export_features  # noqa: E402
from training.onnx_import import freeze_batch_norm, load_feature_graph  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "msaff.onnx"


def _features(net, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return NormalisedFeatures(net.eval())(torch.from_numpy(x)).numpy()


def test_the_shipped_graph_comes_back_with_its_outputs():
    import onnxruntime as ort

    net = models.create("msaff")
    load_feature_graph(net, SHIPPED)
    x = np.random.default_rng(0).random((1, 1, 72, 104)).astype(np.float32)
    ref = ort.InferenceSession(str(SHIPPED), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]
    assert np.abs(_features(net, x) - ref).max() < 1e-5


def test_batch_norm_statistics_survive_the_fold_and_stay_frozen(tmp_path):
    torch.manual_seed(0)
    net = models.create("msaff")
    for m in net.modules():  # statistics that are not the identity, as a trained network has
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    path = tmp_path / "net.onnx"
    export_features(net.eval(), "msaff", path, {})
    back = models.create("msaff")
    load_feature_graph(back, path)
    x = np.random.default_rng(1).random((1, 1, 64, 64)).astype(np.float32)
    assert np.abs(_features(back, x) - _features(net, x)).max() < 1e-5
    # a training step with frozen batch norms moves the weights, never the statistics
    back.train()
    freeze_batch_norm(back)
    stats = [m.running_mean.clone() for m in back.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    opt = torch.optim.SGD(back.parameters(), lr=0.1)
    back(torch.from_numpy(x)).square().mean().backward()
    opt.step()
    after = [m.running_mean for m in back.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert all(torch.equal(a, b) for a, b in zip(stats, after))


def test_a_graph_of_another_architecture_is_refused():
    with pytest.raises(ValueError, match="convolutions"):
        load_feature_graph(models.create("unet32"), SHIPPED)
