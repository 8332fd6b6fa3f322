"""The anchored FocalGatedNet: untrained it IS persistence, it is a function of its own window, it is
level-invariant in the knee, step 1 is the anchor alone, and it learns (the correction head gets a
gradient). Tiny configs, seconds."""

from __future__ import annotations

import pytest
import torch

from kneecast.gait.windows import WindowSpec
from kneecast.training.zoo import SERVED, ModelShape, build

SHAPE = ModelShape(WindowSpec(seq_len=24, label_len=8, pred_len=12), n_channels=3, target_index=1)
TINY = dict(d_model=16, n_heads=2, d_ff=32)


def window(batch: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch, SHAPE.spec.seq_len, SHAPE.n_channels, generator=torch.Generator().manual_seed(seed))


def tiny(**overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return build(SERVED, SHAPE, **TINY, **overrides)


def test_untrained_model_is_persistence():
    x = window(5)
    with torch.no_grad():
        anchored, expected = tiny().eval()(x), build("persistence", SHAPE).eval()(x)
    assert anchored.shape == (5, SHAPE.spec.pred_len)
    torch.testing.assert_close(anchored, expected, atol=0.0, rtol=0)


def test_batch_independence_and_knee_level_invariance():
    model = tiny().eval()
    torch.nn.init.normal_(model.core.head.weight, std=0.5)  # a non-trivial correction
    x = window(6)
    with torch.no_grad():
        together = model(x)
        alone = torch.cat([model(x[i : i + 1]) for i in range(len(x))])
        shifted = x.clone()
        shifted[:, :, SHAPE.target_index] += 3.0  # the same gait at another knee level
        moved = model(shifted)
    torch.testing.assert_close(together, alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(moved, together + 3.0, atol=1e-4, rtol=1e-5)
    assert not torch.allclose(together, build("persistence", SHAPE)(x))  # the correction acts


def test_slope_weights_span_persistence_to_constant_velocity():
    """w = 20 * blend per step: 0 is persistence, 1 constant velocity."""
    model = tiny().eval()
    x = window(3)
    with torch.no_grad():
        model.blend.fill_(1.0 / 20.0)
        torch.testing.assert_close(model.anchor(x), build("constant-velocity", SHAPE)(x), atol=1e-5, rtol=0)
    assert model.blend.requires_grad


def test_correction_learns_from_the_floor():
    """One optimiser step on a target the floor gets wrong moves the forecast off the floor and lowers the loss."""
    model = tiny(dropout=0.0)
    x = window(16)
    y = x[:, -1:, SHAPE.target_index].expand(-1, SHAPE.spec.pred_len) + 0.5  # a constant offset from persistence
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(5):
        loss = torch.nn.functional.mse_loss(model(x), y)
        optimizer.zero_grad()
        loss.backward()
        assert model.core.head.weight.grad.abs().sum() > 0
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


def test_unknown_anchor_and_too_short_a_ramp_are_named():
    with pytest.raises(ValueError, match="anchor must be one of slope"):
        tiny(anchor="mean")
    with pytest.raises(ValueError, match="a ramp from step 1 needs at least 2 steps"):
        tiny(ramp_steps=1)


def test_correction_ramps_from_zero_at_step_one():
    """With ramp_steps R the correction at step h is min(1, (h - 1) / (R - 1)) of the unramped one."""
    ramped = tiny(ramp_steps=5).eval()
    flat = tiny(ramp_steps=0).eval()
    torch.nn.init.normal_(ramped.core.head.weight, std=0.5)
    flat.load_state_dict(ramped.state_dict())
    x = window(4)
    floor = build("persistence", SHAPE)(x)
    with torch.no_grad():
        steps = ((torch.arange(1, SHAPE.spec.pred_len + 1) - 1) / 4).clamp(max=1)
        torch.testing.assert_close(ramped(x) - floor, (flat(x) - floor) * steps, atol=1e-5, rtol=1e-4)


def test_step_one_is_the_anchor_alone_whatever_the_correction_learned():
    """Step 1 is persistence plus the learned slope; step 2 on is corrected."""
    model = tiny().eval()
    torch.nn.init.normal_(model.core.head.weight, std=0.5)
    with torch.no_grad():
        model.blend.fill_(0.01)  # a learned slope weight of 0.2
        x = window(4)
        out, anchor = model(x), model.anchor(x)
    torch.testing.assert_close(out[:, 0], anchor[:, 0], atol=1e-6, rtol=0)
    assert (out[:, 1:] - anchor[:, 1:]).abs().min() > 0
    held, velocity = build("persistence", SHAPE)(x), build("constant-velocity", SHAPE)(x)
    torch.testing.assert_close(out[:, 0], (held + 0.2 * (velocity - held))[:, 0], atol=1e-5, rtol=1e-5)
