"""FLOPs counted from onnxruntime's profile of a real exported graph (tools/bench/flops.py)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gesturestream.tools.bench.flops import core_flop_rate, graph_flops  # noqa: E402


class _Block(torch.nn.Module):
    """Two weight products, a GELU, and a product of two activations (attention's q k^T)."""

    def __init__(self) -> None:
        super().__init__()
        self.first = torch.nn.Linear(64, 32)
        self.second = torch.nn.Linear(32, 16)

    def forward(self, x, keys):
        hidden = self.second(torch.nn.functional.gelu(self.first(x)))  # (1, 5, 16)
        return hidden @ keys.transpose(-1, -2)  # (1, 5, 7)


@pytest.mark.training
def test_matrix_flops_counted_from_the_profile_are_2_m_k_n(tmp_path):
    path = tmp_path / "block.onnx"
    x, keys = torch.zeros(1, 5, 64), torch.zeros(1, 7, 16)
    torch.onnx.export(_Block(), (x, keys), str(path), input_names=["x", "keys"], dynamo=False)
    counted = graph_flops(path, {"x": x.numpy(), "keys": keys.numpy()})
    expected = 2 * 5 * 64 * 32 + 2 * 5 * 32 * 16 + 2 * 5 * 7 * 16
    assert counted["matrix_flops"] == expected
    assert 0 < counted["other_flops"] < expected  # the biases and the GELU, one per element


@pytest.mark.unit
def test_one_core_rate_is_a_plausible_float32_rate():
    rate = core_flop_rate(seconds=0.2, size=256)
    assert 1e8 < rate < 1e13 and np.isfinite(rate)


@pytest.mark.unit
@pytest.mark.parametrize("model_fixture", ["onnx_model", "token_onnx_model"])
def test_a_models_flops_per_session_second_count_its_decoder_and_encoder(request, model_fixture):
    """Also for a model with pose tokens (the bundled one): its step takes the draw's noise."""
    from gesturestream.tools.bench.flops import model_flops

    model = request.getfixturevalue(model_fixture)
    report = model_flops(model)
    per_call = sum(report[k]["matrix_flops"] + report[k]["other_flops"] for k in ("decoder_step", "encoder_call"))
    assert report["decoder_step"]["matrix_flops"] > 0 and report["encoder_call"]["matrix_flops"] > 0
    assert report["flops_per_session_second"] == pytest.approx(per_call * model.fps / model.keyframe_interval)
