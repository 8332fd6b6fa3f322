"""Measurement: the one package that times models and loads the service (`kneecast bench`, `kneecast loadtest`).

- `model_timing`: `kneecast bench`, every model-timing figure (batch 1, per window by batch size, zoo archs).
- `roofline`: FLOPs per window from the graph; the floor: its matrix products alone, timed at its own shapes.
- `serve_paper`: train, export, serve and load-test the paper preset in one command.
- `load_generator`: open-loop streaming sessions on a fixed clock, latency from the schedule.
- `stream_load`: `kneecast loadtest`, measured runs and sweeps with the server's own metrics and CPU.
- `frame_cost`: `kneecast loadtest --frames-cost`, the server's CPU per 1000 frames.
- `server_process`: `kneecast serve` in a subprocess, and the one CPU accounting of all the figures.
- `server_metrics`: /metrics scrapes and their difference; `report`: JSON, Markdown and plots.
- `chaos`: `kneecast loadtest --chaos`, the healthy load beside a hostile mix, server RSS/fds/readiness sampled.
- `replicas`: `kneecast loadtest --replicas N`, replicas behind HAProxy, one killed, reconnecting sessions.
"""
