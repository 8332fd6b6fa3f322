"""The anchored FocalGatedNet: untrained it IS its floor, it is a function of its own window, it is
level-invariant in the knee, and it learns (the correction head gets a gradient). Tiny configs, seconds."""

from __future__ import annotations

import pytest
import torch

from kneecast.gait.windows import WindowSpec
from kneecast.training.zoo import ModelShape, build

SHAPE = ModelShape(WindowSpec(seq_len=24, label_len=8, pred_len=12), n_channels=3, target_index=1)
TINY = dict(d_model=16, n_heads=2, d_ff=32)
VARIANTS = {"focalgatednet-anchored": "constant-velocity", "focalgatednet-anchored-persistence": "persistence",
            "focalgatednet-anchored-step1": "constant-velocity", "focalgatednet-anchored-slope": "persistence",
            "focalgatednet-anchored-slope-ramp20": "persistence"}
# the blend: p + 1 * (cv - p); the slope: p + 0 * (cv - p)
EXACT = {"focalgatednet-anchored": 1e-6, "focalgatednet-anchored-persistence": 0.0,
         "focalgatednet-anchored-step1": 1e-6, "focalgatednet-anchored-slope": 0.0,
         "focalgatednet-anchored-slope-ramp20": 0.0}


def window(batch: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch, SHAPE.spec.seq_len, SHAPE.n_channels, generator=torch.Generator().manual_seed(seed))


def tiny(name: str, **overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return build(name, SHAPE, **TINY, **overrides)


@pytest.mark.parametrize("name,floor", VARIANTS.items())
def test_untrained_model_is_its_floor(name, floor):
    x = window(5)
    with torch.no_grad():
        anchored, expected = tiny(name).eval()(x), build(floor, SHAPE).eval()(x)
    assert anchored.shape == (5, SHAPE.spec.pred_len)
    torch.testing.assert_close(anchored, expected, atol=EXACT[name], rtol=0)


@pytest.mark.parametrize("name", VARIANTS)
def test_batch_independence_and_knee_level_invariance(name):
    model = tiny(name).eval()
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
    assert not torch.allclose(together, build(VARIANTS[name], SHAPE)(x))  # the correction acts


def test_blend_moves_between_the_floors():
    """The blend weights span persistence (w = 0) to constant velocity (w = 1) per step."""
    model = tiny("focalgatednet-anchored").eval()
    x = window(3)
    with torch.no_grad():
        model.blend.copy_(-1.0 / (20.0 * model.ramp))  # w = 0 at every step
        torch.testing.assert_close(model(x), build("persistence", SHAPE)(x), atol=1e-6, rtol=0)
    assert model.blend.requires_grad and not tiny("focalgatednet-anchored-persistence").blend.requires_grad


def test_correction_learns_from_the_floor():
    """One optimiser step on a target the floor gets wrong moves the forecast off the floor and lowers the loss."""
    model = tiny("focalgatednet-anchored", dropout=0.0)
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


def test_unknown_anchor_is_named():
    with pytest.raises(ValueError, match="anchor must be one of"):
        tiny("focalgatednet-anchored", anchor="mean")


def test_correction_ramps_from_zero_at_the_present():
    """With the ramp the correction at step h is min(1, h/ramp_steps) of the unramped one (same weights)."""
    ramped = tiny("focalgatednet-anchored", ramp_steps=4).eval()
    flat = tiny("focalgatednet-anchored", ramp_steps=0).eval()
    torch.nn.init.normal_(ramped.core.head.weight, std=0.5)
    flat.load_state_dict(ramped.state_dict())
    x = window(4)
    floor = build("constant-velocity", SHAPE)(x)  # the blend starts at constant velocity
    with torch.no_grad():
        steps = (torch.arange(1, SHAPE.spec.pred_len + 1) / 4).clamp(max=1)
        torch.testing.assert_close(ramped(x) - floor, (flat(x) - floor) * steps, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name", ["focalgatednet-anchored-step1", "focalgatednet-anchored-free-blend",
                                  "focalgatednet-anchored-slope", "focalgatednet-anchored-slope-ramp20"])
def test_ramp_from_step_one_leaves_step_one_at_the_anchor(name):
    """Whatever the correction learned, step 1 is the anchor alone (constant velocity for step1, persistence
    plus the learned slope for slope) and step 2 on is corrected."""
    model = tiny(name).eval()
    torch.nn.init.normal_(model.core.head.weight, std=0.5)
    with torch.no_grad():
        model.blend.fill_(0.01)  # a learned slope weight of 0.2 (slope) / a blend off constant velocity (step1)
        x = window(4)
        out, anchor = model(x), model.anchor(x)
    torch.testing.assert_close(out[:, 0], anchor[:, 0], atol=1e-6, rtol=0)
    assert (out[:, 1:] - anchor[:, 1:]).abs().min() > 0
    if "slope" not in name:  # the blend's departure is zero at step 1: step 1 is constant velocity exactly
        torch.testing.assert_close(out[:, 0], build("constant-velocity", SHAPE)(x)[:, 0], atol=1e-6, rtol=0)
    else:  # the slope is not ramped: step 1 learns how much of the velocity to extrapolate
        held, velocity = build("persistence", SHAPE)(x), build("constant-velocity", SHAPE)(x)
        torch.testing.assert_close(out[:, 0], (held + 0.2 * (velocity - held))[:, 0], atol=1e-5, rtol=1e-5)


def test_ramp_from_step_one_needs_two_steps():
    with pytest.raises(ValueError, match="a ramp from step 1 needs at least 2 steps"):
        tiny("focalgatednet-anchored-step1", ramp_steps=1)


def test_slope_ramp20_reaches_the_full_correction_at_step_20():
    """ramp20's correction grows as (h - 1) / 19 and is whole from step 20 on (a 30-step forecast here)."""
    shape = ModelShape(WindowSpec(seq_len=24, label_len=8, pred_len=30), n_channels=3, target_index=1)
    torch.manual_seed(0)
    model = build("focalgatednet-anchored-slope-ramp20", shape, **TINY)
    expected = ((torch.arange(1, 31) - 1) / 19).clamp(max=1.0)
    torch.testing.assert_close(model.ramp, expected, atol=1e-7, rtol=0)
    assert model.ramp[19] == 1.0 and model.ramp[18] < 1.0


def test_slope_cv1_step_one_is_constant_velocity_whatever_it_learned():
    """Untrained: constant velocity at step 1, persistence after it. Trained (a non-zero correction and
    slope weights): step 1 is still exactly constant velocity, and the slope weights act from step 2 on."""
    model = tiny("focalgatednet-anchored-slope-cv1").eval()
    x = window(4)
    held, velocity = build("persistence", SHAPE)(x), build("constant-velocity", SHAPE)(x)
    with torch.no_grad():
        untrained = model(x)
        torch.testing.assert_close(untrained[:, 0], velocity[:, 0], atol=1e-6, rtol=0)
        torch.testing.assert_close(untrained[:, 1:], held[:, 1:], atol=0.0, rtol=0)
        torch.nn.init.normal_(model.core.head.weight, std=0.5)
        model.blend.fill_(0.01)  # slope weight 0.2 wherever it is free
        out = model(x)
    torch.testing.assert_close(out[:, 0], velocity[:, 0], atol=1e-6, rtol=0)
    torch.testing.assert_close(model.anchor(x)[:, 1:], (held + 0.2 * (velocity - held))[:, 1:], atol=1e-5, rtol=1e-5)
    assert (out[:, 1:] - model.anchor(x)[:, 1:]).abs().min() > 0


def test_free_blend_weights_move_unramped_from_step_two():
    """free-blend: the blend weight is 1 + 20 * blend at every step but the first, where it stays 1; step1's
    departure is scaled by the ramp (h - 1) / (pred_len - 1) instead."""
    x = window(4)
    held, velocity = build("persistence", SHAPE)(x), build("constant-velocity", SHAPE)(x)
    for name, scale in (("focalgatednet-anchored-free-blend", None), ("focalgatednet-anchored-step1", "ramp")):
        model = tiny(name).eval()
        with torch.no_grad():
            model.blend.fill_(-0.01)  # a departure of -0.2 from constant velocity wherever it is free
            weight = 1.0 - 0.2 * (model.ramp if scale else (model.ramp > 0).float())
            torch.testing.assert_close(model.anchor(x), held + weight * (velocity - held), atol=1e-5, rtol=1e-5)
        assert weight[0] == 1.0 and (weight[1:] < 1.0).all()
