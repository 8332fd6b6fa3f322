"""Every accuracy figure in the README and docs/report/accuracy.md is its committed summary's
(docs/results/accuracy/*/summary.json, written by run_all.sh with its provenance), and the served
variant is the one the validation-only rule chose: a stale or hand-edited figure fails here."""

from __future__ import annotations

import importlib.util
import json
from tests.common import REPO

spec = importlib.util.spec_from_file_location("tables", REPO / "docs" / "report" / "accuracy" / "tables.py")
tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tables)


def test_every_table_block_equals_its_summary():
    for path in (tables.REPORT, tables.README, tables.INTERVALS):
        text = path.read_text()
        assert tables.BLOCK.search(text), f"{path.name} has no tables.py block"
        assert tables.refreshed(text) == text, f"{path.name}: run python docs/report/accuracy/tables.py --write"


def test_the_served_variant_is_the_rule_s_choice_on_validation_data_only():
    chosen, _ = tables.choose()
    assert tables.served() == chosen
    for name in tables.SETS:
        design = tables.load(f"{name}-design")
        assert design["args"]["score"] == "val" and chosen in design["summary"]
        final = tables.load(name)
        assert final["args"]["score"] == "test" and chosen in final["summary"]


def test_every_summary_says_where_it_came_from():
    for summary in sorted(tables.RESULTS.glob("*/summary.json")):
        provenance = json.loads(summary.read_text())["provenance"]
        assert all(provenance.get(k) for k in ("cpu", "date", "commit", "command")), summary
        assert not provenance["commit"].endswith("-dirty"), f"{summary}: measured on uncommitted code"
