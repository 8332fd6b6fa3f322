"""The server's own view: /metrics histograms scraped before and after a run, and their difference.

Quantiles come from the cumulative buckets by linear interpolation, as Prometheus'
`histogram_quantile` computes them, so these figures match what a Grafana dashboard shows.
"""

from __future__ import annotations

import math

import httpx
from prometheus_client.parser import text_string_to_metric_families


def scrape(http_url: str, token: str | None = None) -> dict:
    """{"histograms": {name: {"buckets": {le: count}, "sum": s, "count": n}}, "counters": {name: value}}.

    Label sets are summed: a run reads one model, and per-code error counters are kept by code."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    text = httpx.get(f"{http_url.rstrip('/')}/metrics", headers=headers, timeout=10).text
    histograms: dict[str, dict] = {}
    counters: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        if family.type == "histogram":
            entry = histograms.setdefault(family.name, {"buckets": {}, "sum": 0.0, "count": 0.0})
            for sample in family.samples:
                if sample.name.endswith("_bucket"):
                    le = float(sample.labels["le"])
                    entry["buckets"][le] = entry["buckets"].get(le, 0.0) + sample.value
                elif sample.name.endswith("_sum"):
                    entry["sum"] += sample.value
                elif sample.name.endswith("_count"):
                    entry["count"] += sample.value
        elif family.type == "counter":
            for sample in family.samples:
                if sample.name.endswith("_total"):
                    code = sample.labels.get("code")
                    key = f"{sample.name}{{code={code}}}" if code else sample.name
                    counters[key] = counters.get(key, 0.0) + sample.value
    return {"histograms": histograms, "counters": counters}


def bucket_quantile(q: float, buckets: dict[float, float]) -> float | None:
    """Prometheus histogram_quantile over cumulative {upper_bound: count} buckets."""
    bounds = sorted(buckets)
    if not bounds or buckets[bounds[-1]] <= 0:
        return None
    total = buckets[bounds[-1]]
    rank = q * total
    lower, below = 0.0, 0.0
    for upper in bounds:
        count = buckets[upper]
        if count >= rank:
            if math.isinf(upper):
                return lower  # beyond the last finite bucket: its bound is all we know
            width = count - below
            return lower + (upper - lower) * ((rank - below) / width if width > 0 else 0.0)
        lower, below = upper, count
    return lower


def difference(before: dict, after: dict) -> dict:
    """Per-histogram summary of what happened between two scrapes, times in ms where the metric is
    in seconds; and every counter's increase."""
    histograms = {}
    for name, end in after["histograms"].items():
        start = before["histograms"].get(name, {"buckets": {}, "sum": 0.0, "count": 0.0})
        buckets = {le: end["buckets"][le] - start["buckets"].get(le, 0.0) for le in end["buckets"]}
        count = end["count"] - start["count"]
        scale = 1000.0 if name.endswith("_seconds") else 1.0
        summary = {"count": count, "unit": "ms" if scale == 1000.0 else "1",
                   "mean": (end["sum"] - start["sum"]) / count * scale if count else None}
        for q in (0.5, 0.9, 0.99):
            value = bucket_quantile(q, buckets)
            summary[f"p{q * 100:g}"] = value * scale if value is not None else None
        histograms[name] = summary
    counters = {name: value - before["counters"].get(name, 0.0) for name, value in after["counters"].items()}
    return {"histograms": histograms, "counters": {k: v for k, v in counters.items() if v}}
