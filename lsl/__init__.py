"""The Lab Streaming Layer bridge (docs/lsl.md): LSL streams in, aligned online onto the model's clock, kneecast forecasts out."""
