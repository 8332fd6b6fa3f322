"""Where a published figure came from: the CPU, the date, the commit and the command, inside the JSON.

Every report a measuring command writes carries `provenance()` at its top level, so a figure quoted in
the README or docs/ can be traced to the machine, the code and the command line that produced it
(docs/results/, tests/unit/test_readme_results.py). Standard library only: the serving install imports it.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent  # the checkout, when kneecast runs from one (an editable install)
RUNTIMES = ("onnxruntime", "openvino", "torch")  # what computes the timed figures
# what a figure a `kneecast` command writes can depend on: the package's code, its models, its install.
# "-dirty" means one of these differs from the commit; edits to docs, tests or records do not count.
PRODUCT = ("kneecast", "gait", "training", "export", "service", "clients", "loadtest", "lsl", "ros2", "models", "pyproject.toml", "setup.py")
_command: list[str] | None = None  # the arguments `kneecast` was run with, set by kneecast.cli.main


def record_command(argv: list[str], program: tuple[str, ...] = ("kneecast",)) -> None:
    """Remember the `kneecast` arguments (or a module's: `program` ("python", "-m", "kneecast.x")), so a
    report says the command, not the Python process (a test runner calling `main([...])` is not the
    command line)."""
    global _command
    _command = [*program, *argv]


def command_line() -> str:
    """`kneecast ARGS` as run, shell-quoted; outside the CLI, the process's own command line."""
    if _command is not None:
        return shlex.join(_command)
    return shlex.join(sys.argv)


def cpuinfo() -> dict[str, str]:
    """The first processor's fields in /proc/cpuinfo (none off Linux)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def cpu_model(info: dict[str, str] | None = None) -> str:
    """The CPU's model name from /proc/cpuinfo (or the `cpuinfo()` fields given), else what `platform` knows."""
    info = cpuinfo() if info is None else info
    return info.get("model name") or platform.processor() or platform.machine() or "unknown"


def git_commit(repository: Path = REPOSITORY, paths: tuple[str, ...] = ()) -> str | None:
    """HEAD of `repository`, with "-dirty" when tracked files differ from it (as `git describe --dirty`;
    with `paths`, only changes below those paths count); None when kneecast does not run from a git
    checkout (an installed package, a container) or git is missing."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(repository), *args], capture_output=True, text=True, check=True,
                              timeout=10).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != repository:
            return None  # installed inside someone else's checkout (a venv in a repository): not our commit
        commit = git("rev-parse", "HEAD")
        return commit + "-dirty" if git("status", "--porcelain", "--untracked-files=no", "--", *paths) else commit
    except (OSError, subprocess.SubprocessError):
        return None


def checkout_models(repository: Path = REPOSITORY) -> dict[str, dict[str, str]]:
    """The sha256 of every model file in the checkout's models/ ("NAME/VERSION": {variant: sha256}, from
    the manifests): a "-dirty" commit does not say which model a figure was measured on."""
    found = {}
    for manifest in sorted((repository / "models").glob("*/*/manifest.json")):
        try:
            files = json.loads(manifest.read_text())["files"]
            found[f"{manifest.parent.parent.name}/{manifest.parent.name}"] = {v: f["sha256"] for v, f in files.items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue  # half-written or not a manifest: no model the service would serve
    return found


def versions() -> dict[str, str]:
    """Python and the runtimes that are installed (read from their metadata, not imported)."""
    found = {"python": platform.python_version()}
    for name in RUNTIMES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return found


def provenance() -> dict:
    """The "provenance" entry of a report, taken when it is written: the load average says how busy the
    cores were over the run's last minutes (the run itself included). The commit is "-dirty" when the
    product's code or models differ from it (`PRODUCT`). No commit, no models: outside a checkout,
    models/ is not the code's."""
    commit = git_commit(paths=PRODUCT)
    return {"cpu": cpu_model(), "cores": os.cpu_count(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "commit": commit, "command": command_line(), "models": checkout_models() if commit else None,
            "versions": versions(),
            "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None}
