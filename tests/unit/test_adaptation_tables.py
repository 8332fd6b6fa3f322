"""Every adaptation figure in docs/training.md is its committed run's (docs/results/adaptation/*-test.json,
written by docs/report/adaptation/measure.py with its provenance), and the recipe it reports was chosen
on validation wearers: a stale or hand-edited figure fails here."""

from __future__ import annotations

import importlib.util

from kneecast.training.config import AdaptConfig
from tests.common import REPO

spec = importlib.util.spec_from_file_location("adaptation_tables", REPO / "docs" / "report" / "adaptation" / "tables.py")
tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tables)


def test_the_block_equals_its_runs():
    text = tables.DOC.read_text()
    assert tables.BLOCK.search(text), "docs/training.md has no adaptation tables.py block"
    assert tables.refreshed(text) == text, "run python docs/report/adaptation/tables.py --write"


def test_each_test_run_used_the_shipped_recipe_and_says_where_it_came_from():
    for name in tables.SETS:
        for role in ("validation", "test"):
            report = tables.load(f"{name}-{role}")
            assert report["role"] == role and report["set"] == name
            assert report["recipe"]["lr"] == AdaptConfig.lr and report["recipe"]["budget_s"] == AdaptConfig.budget_s
            provenance = report["provenance"]
            assert all(provenance.get(k) for k in ("cpu", "date", "commit", "command")), name
            assert not provenance["commit"].endswith("-dirty"), f"{name}-{role}: measured on uncommitted code"


def test_the_end_to_end_run_is_the_command_with_the_shipped_defaults():
    run = tables.load("cli-run")
    provenance = run["provenance"]
    assert provenance["command"].startswith("kneecast adapt ") and "--lr" not in provenance["command"]
    assert not provenance["commit"].endswith("-dirty") and run["seconds"]["adapt"] == AdaptConfig.seconds
