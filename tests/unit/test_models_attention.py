"""The attention models (FocalGatedNet and ablations, Informer, Autoformer): the behaviour the public
FocalGatedNet code gets wrong, the DCF equations, and exact ONNX export. Tiny configs, CPU, seconds."""

from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
import torch

from kneecast.gait.windows import WindowSpec
from kneecast.training.models.focalgatednet import GLU, DCFAttention
from kneecast.training.zoo import ABLATIONS, ModelShape, build

SHAPE = ModelShape(WindowSpec(seq_len=24, label_len=8, pred_len=12), n_channels=3, target_index=1)
TINY = dict(d_model=16, n_heads=2, d_ff=32)
MODELS = (*ABLATIONS, "informer", "autoformer")


def tiny(name: str, **overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return build(name, SHAPE, **TINY, **overrides)


def window(batch: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch, SHAPE.spec.seq_len, SHAPE.n_channels, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", MODELS)
def test_forecast_shape_and_batch_independence(name):
    model = tiny(name).eval()
    x = window(6)
    with torch.no_grad():
        together = model(x)
        alone = torch.cat([model(x[i : i + 1]) for i in range(len(x))])
    assert together.shape == (6, SHAPE.spec.pred_len)
    torch.testing.assert_close(together, alone, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", MODELS)
def test_forecast_reads_the_encoder(name):
    """Changing only frames the decoder's label part does not contain must change the forecast."""
    model = tiny(name).eval()
    x = window(2)
    early = x.clone()
    early[:, : SHAPE.spec.seq_len - SHAPE.spec.label_len] += torch.randn_like(early[:, : SHAPE.spec.seq_len - SHAPE.spec.label_len])
    with torch.no_grad():
        assert (model(x) - model(early)).abs().max() > 1e-4


@pytest.mark.parametrize("name", MODELS)
def test_every_parameter_gets_a_gradient(name):
    model = tiny(name, dropout=0.0).train()
    model(window(4)).pow(2).mean().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"{name}: parameters without gradient: {dead}"


def test_ablations_differ_structurally():
    def parts(model):
        return {type(m).__name__ for m in model.decoder.modules()}

    models = {name: tiny(name) for name in ABLATIONS}
    assert {"DCFAttention", "GLU"} <= parts(models["focalgatednet"])
    assert "DCFAttention" in parts(models["focalgatednet-dcf-only"]) and "GLU" not in parts(models["focalgatednet-dcf-only"])
    assert "GLU" in parts(models["focalgatednet-glu-only"]) and "DCFAttention" not in parts(models["focalgatednet-glu-only"])
    assert not {"DCFAttention", "GLU"} & parts(models["transformer"])
    assert [(m.config.dcf, m.config.glu) for m in models.values()] == [(True, True), (True, False), (False, True), (False, False)]
    counts = {sum(p.numel() for p in m.parameters()) for m in models.values()}
    assert len(counts) == 4


def test_presets_and_config_errors():
    paper = build("focalgatednet", ModelShape(WindowSpec(), 40, 39), preset="paper").config
    assert (paper.d_model, paper.n_heads, paper.e_layers, paper.d_layers, paper.d_ff, paper.dropout) == (512, 8, 3, 2, 2048, 0.05)
    assert (paper.seq_len, paper.label_len, paper.pred_len, paper.n_channels) == (128, 64, 100, 40)
    assert paper.scale == pytest.approx(1 / math.sqrt(512 * 8))
    assert build("focalgatednet", SHAPE, dcf_scale="reference", **TINY).config.scale == pytest.approx(1 / math.sqrt(16 / 2))
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        build("focalgatednet", SHAPE, preset="huge")
    with pytest.raises(ValueError, match="d_modle"):
        build("focalgatednet", SHAPE, d_modle=8)
    with pytest.raises(ValueError, match="glu_axis"):
        build("focalgatednet", SHAPE, glu_axis="depth", **TINY)
    with pytest.raises(ValueError, match="dcf_scale"):
        build("focalgatednet", SHAPE, dcf_scale="tiny", **TINY)


def test_glu_gates_the_decoder_time_axis_by_default():
    model = tiny("focalgatednet")
    glu = next(m for m in model.modules() if isinstance(m, GLU))
    assert glu.gate.in_features == SHAPE.spec.label_len + SHAPE.spec.pred_len
    # Time-axis GLU mixes steps: perturbing one decoder step changes the GLU output at other steps.
    h = torch.randn(1, SHAPE.spec.label_len + SHAPE.spec.pred_len, TINY["d_ff"])
    bumped = h.clone()
    bumped[:, 0] += 1.0
    assert (glu(h) - glu(bumped))[:, 1:].abs().max() > 0
    channel = tiny("focalgatednet", glu_axis="channel")
    glu = next(m for m in channel.modules() if isinstance(m, GLU))
    assert glu.gate.in_features == TINY["d_ff"]
    assert channel.eval()(window(2)).shape == (2, SHAPE.spec.pred_len)


@pytest.mark.parametrize("cross,causal", [(False, False), (False, True), (True, False)])
def test_dcf_follows_the_equations(cross, causal):
    torch.manual_seed(0)
    d, h, lq, lk = 8, 2, 5, 7 if cross else 5
    dcf = DCFAttention(d, h, dropout=0.0, scale=1 / math.sqrt(d * h), cross=cross)
    x_q, x_kv = torch.randn(3, lq, d), torch.randn(3, lk, d)
    q, k, v = dcf.query(x_q), dcf.key(x_kv), dcf.value(x_kv)
    outs = []
    for b in range(3):  # one sample, one head at a time, straight from the paper
        heads = []
        for i in range(h):
            s = slice(i * d // h, (i + 1) * d // h)
            a = torch.softmax(q[b, :, s] @ k[b, :, s].T / math.sqrt(d * h), dim=-1)
            if causal:  # eq. (3): A ⊙ M on the softmax output (the normaliser still counts masked keys)
                a = a * torch.ones(lq, lk).tril()
            heads.append(a @ v[b, :, s])
        c = torch.cat(heads, dim=-1)
        w = torch.softmax(c, dim=-1)
        outs.append(torch.cat([w, c if cross else v[b]], dim=-1) @ dcf.out.weight.T + dcf.out.bias)
    torch.testing.assert_close(dcf(x_q, x_kv, causal=causal), torch.stack(outs))


def test_informer_is_deterministic_in_eval():
    model = tiny("informer").eval()
    x = window(3)
    with torch.no_grad():
        torch.testing.assert_close(model(x), model(x), atol=0, rtol=0)
        torch.manual_seed(123)
        first = model(x)
        torch.manual_seed(456)
        torch.testing.assert_close(model(x), first, atol=0, rtol=0)


def test_informer_samples_keys_at_random_only_in_training():
    model = tiny("informer", dropout=0.0).train()
    x = window(3)
    with torch.no_grad():
        torch.manual_seed(1)
        first = model(x)
        torch.manual_seed(2)
        assert (model(x) - first).abs().max() > 0


def test_autocorrelation_dft_matches_fft():
    from kneecast.training.models.autoformer import AutoCorrelation

    for length in (24, 25):
        q, k = torch.randn(2, 3, length, 4), torch.randn(2, 3, length, 4)
        spectrum = torch.fft.rfft(q, dim=2) * torch.conj(torch.fft.rfft(k, dim=2))
        expected = torch.fft.irfft(spectrum, n=length, dim=2).mean(dim=(1, 3))
        torch.testing.assert_close(AutoCorrelation(1, length).mean_correlation(q, k), expected, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name", MODELS)
def test_onnx_export_matches_eager_at_any_batch(name):
    ort = pytest.importorskip("onnxruntime")
    model = tiny(name).eval()
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, window(1), buffer, opset_version=17, dynamo=False, input_names=["x"],
                          output_names=["forecast"], dynamic_axes={"x": {0: "batch"}, "forecast": {0: "batch"}})
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    for batch in (1, 5):
        x = window(batch, seed=batch + 10)
        with torch.no_grad():
            expected = model(x).numpy()
        (got,) = session.run(None, {"x": x.numpy()})
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, atol=1e-4, rtol=0)
