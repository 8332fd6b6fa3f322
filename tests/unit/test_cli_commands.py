"""The `kneecast` command's list: every EXTRAS entry names a command and a real pyproject extra, and
where everything is installed (this venv) every command is listed. The serving install's shorter
list is checked in test_service_install."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys

import pytest

from kneecast.cli import COMMAND_PACKAGES, build_parser, missing_distributions


def test_every_extras_entry_names_a_command_and_a_real_extra():
    commands = set(re.findall(r"^    ([a-z][a-z0-9-]*)", build_parser().format_help(), flags=re.MULTILINE))
    declared = 0
    for package in COMMAND_PACKAGES:
        for command, extra in getattr(importlib.import_module(f"kneecast.{package}.cli"), "EXTRAS", {}).items():
            assert command in commands, (package, command)
            assert missing_distributions(extra) == []  # raises for an extra pyproject does not define
            declared += 1
    assert declared >= 6  # train, experiment, export, model, bench, loadtest


def test_an_undefined_extra_is_an_error():
    with pytest.raises(ValueError, match="'trian' is not an extra of kneecast"):
        missing_distributions("trian")


def test_the_full_install_lists_every_command():
    help_text = subprocess.run([sys.executable, "-m", "kneecast", "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("synth", "train", "experiment", "export", "model", "serve", "replay", "loadtest", "bench"):
        assert f"\n    {command}" in help_text, command
    assert "service-bench" not in help_text
