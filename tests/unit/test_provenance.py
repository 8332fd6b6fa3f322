"""The provenance every report carries: the CPU, the date, the commit (dirty or not) and the command, so
a published figure traces to the run that produced it (tests/unit/test_readme_results.py reads it back)."""

from __future__ import annotations

import datetime
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from kneecast import provenance
from kneecast.loadtest.report import write_json
from tests.common import REPO



def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True, check=True).stdout.strip()


def test_provenance_names_cpu_date_commit_command_and_runtimes(monkeypatch):
    monkeypatch.setattr(provenance, "_command", ["kneecast", "bench", "--quick", "--out", "reports/my bench"])
    p = provenance.provenance()
    assert p["cpu"] and p["cpu"] != "unknown" and p["cores"] >= 1
    when = datetime.datetime.fromisoformat(p["date"])
    assert when.utcoffset() == datetime.timedelta(0)
    assert abs((datetime.datetime.now(datetime.timezone.utc) - when).total_seconds()) < 60
    assert p["command"] == "kneecast bench --quick --out 'reports/my bench'"  # quoted as a shell would need it
    assert p["versions"]["python"] and p["versions"]["onnxruntime"]
    if (REPO / ".git").exists():
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", *provenance.PRODUCT))  # docs, tests, records do not count
        assert p["commit"] == head + ("-dirty" if dirty else "")
        for manifest in REPO.glob("models/*/*/manifest.json"):  # which model files, since -dirty does not say
            files = json.loads(manifest.read_text())["files"]
            assert p["models"][f"{manifest.parent.parent.name}/{manifest.parent.name}"] == {v: f["sha256"] for v, f in files.items()}
    json.dumps(p)  # JSON as it is


def test_a_dirty_tree_and_no_checkout_are_said(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    git("init", "-q", cwd=repo)
    (repo / "f.txt").write_text("one\n")
    git("add", "f.txt", cwd=repo)
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one", cwd=repo)
    head = git("rev-parse", "HEAD", cwd=repo)
    assert provenance.git_commit(repo.resolve()) == head
    (repo / "untracked.txt").write_text("not part of the commit's code\n")
    assert provenance.git_commit(repo.resolve()) == head
    (repo / "f.txt").write_text("two\n")
    assert provenance.git_commit(repo.resolve()) == head + "-dirty"
    # An installed package: a folder that is not a checkout, or one inside someone else's checkout.
    assert provenance.git_commit(tmp_path.resolve()) is None
    (repo / "site-packages").mkdir()
    assert provenance.git_commit((repo / "site-packages").resolve()) is None


def test_the_cli_records_its_command_and_reports_carry_it(tmp_path, monkeypatch):
    from kneecast.cli import main

    monkeypatch.setattr(provenance, "_command", None)
    assert provenance.command_line() == shlex.join(sys.argv)  # outside the CLI: the process's own command line
    with pytest.raises(SystemExit):
        main(["loadtest", "--levels", "1,2", "--out", str(tmp_path)])  # refused after parsing: recorded all the same
    assert provenance.command_line() == f"kneecast loadtest --levels 1,2 --out {tmp_path}"
    write_json({"figure": 1.5}, tmp_path / "report.json")
    report = json.loads((tmp_path / "report.json").read_text())
    assert list(report) == ["provenance", "figure"] and report["figure"] == 1.5
    assert report["provenance"]["command"] == f"kneecast loadtest --levels 1,2 --out {tmp_path}"
    assert {"cpu", "cores", "date", "commit", "command", "versions"} <= set(report["provenance"])
