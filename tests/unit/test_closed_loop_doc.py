"""docs/closed-loop.md's table holds exactly the figures of the committed closed-loop JSONs."""

from __future__ import annotations

import json

from tests.common import REPO


def test_every_figure_of_the_table_comes_from_its_json():
    doc = (REPO / "docs" / "closed-loop.md").read_text()
    for path in sorted((REPO / "docs" / "results" / "closed-loop").glob("*.json")):
        report = json.loads(path.read_text())
        c = report["commands"]
        cells = [f"{report['lag_ms']:g} ms", f"{report['horizon_ms']} ms"] + [
            f"{c[name]['rms_deg']:.2f} / {c[name]['residual_lag_ms']:+.0f}" for name in ("hold", "constant_velocity", "kneecast")
        ] + [f"{100 * report['rms_reduction_vs_hold']:.0f} %"]
        assert " | ".join(cells) in doc, (path.name, cells)
        assert report["provenance"]["command"].startswith("kneecast closed-loop")


def test_the_open_source_leg_table_comes_from_its_jsons():
    doc = (REPO / "docs" / "closed-loop.md").read_text()
    for path in sorted((REPO / "docs" / "results" / "closed-loop" / "osl").glob("*.json")):
        report = json.loads(path.read_text())
        rms, period = report["tracking_rms_deg"], report["loop_period_ms"]
        cells = [f"{report['lag_ms']:g} ms", f"{report['horizon_ms']:g} ms", f"{rms['hold']:.2f}", f"{rms['kneecast']:.2f}",
                 f"{100 * report['rms_reduction_vs_hold']:.0f} %", f"{period['p50']:.2f} / {period['p99']:.2f} ms"]
        assert " | ".join(cells) in doc, (path.name, cells)
        assert report["provenance"]["command"].startswith("python -m kneecast.clients.examples.osl_feedforward")
        assert report["offline"] and report["control_mode"] == "POSITION"
