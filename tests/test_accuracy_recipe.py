"""docs/report/accuracy/run_all.sh's full-comparison targets evaluate EVERY zoo model: the two processes
side by side split the zoo between them, each name once, and the tables pass lists them all, so a model
added to training/zoo.py without the recipe fails here instead of silently missing from the 30-minute table."""

from __future__ import annotations

import re
from pathlib import Path

from kneecast.training.zoo import ARCHITECTURES

RUN_ALL = Path(__file__).parents[1] / "docs" / "report" / "accuracy" / "run_all.sh"


def names(variable: str) -> list[str]:
    return re.search(rf"^\s*{variable}=(\S+)$", RUN_ALL.read_text(), re.MULTILINE).group(1).split(",")


def test_full_comparison_splits_every_zoo_model_between_the_two_processes_once():
    first, second = names("HALF1"), names("HALF2")
    assert sorted(first + second) == sorted(ARCHITECTURES)
    assert sorted(names("ALL")) == sorted(ARCHITECTURES)


def test_thirty_minute_target_writes_its_own_folder_at_its_own_budget():
    text = RUN_ALL.read_text()
    assert re.search(r"uci-30min\) set -- \$UCI --max-train-windows 1152 --out \"\$\{OUT:-docs/report/accuracy/uci-30min\}\"", text)
