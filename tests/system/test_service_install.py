"""The serving install (the Dockerfile's steps, replayed in a fresh venv without torch) and start-up refusal.

In that venv: `kneecast --help` lists only the commands that work there, `kneecast replay` writes its
CSV without matplotlib, and a full checkout installed without its extras hides the commands that
need them and names the extra to install."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from kneecast.service.background import free_port
from tests.common import MODELS, REPO



def dockerfile_install_steps() -> list[tuple[str, list[str]]]:
    """(instruction, arguments) between the Dockerfile's serving-install markers."""
    lines = (REPO / "Dockerfile").read_text().split("# serving-install:begin", 1)[1].split("# serving-install:end", 1)[0]
    steps = []
    for line in lines.splitlines()[1:]:
        if line.strip() and not line.lstrip().startswith("#"):  # Docker reads a # line as a comment
            instruction, rest = line.split(maxsplit=1)
            steps.append((instruction, shlex.split(rest) if instruction == "COPY" else [rest]))
    return steps


def listed_commands(kneecast: Path, cwd: Path, env: dict) -> set[str]:
    """The subcommands `kneecast --help` lists (argparse indents each by four spaces)."""
    help_text = subprocess.run([str(kneecast), "--help"], cwd=cwd, env=env, capture_output=True, text=True, check=True).stdout
    return set(re.findall(r"^    ([a-z][a-z0-9-]*)", help_text, flags=re.MULTILINE))


def wait_ready(url: str, process: subprocess.Popen, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"server exited with {process.returncode}: {process.stdout.read()}")
        try:
            if urllib.request.urlopen(f"{url}/v2/health/ready", timeout=1).status == 200:
                return
        except (urllib.error.URLError, ConnectionError):
            time.sleep(0.2)
    raise AssertionError("server not ready in time")


@pytest.mark.serving_install
def test_serving_install_has_no_torch_and_serves(tmp_path):
    app, venv = tmp_path / "app", tmp_path / "venv"
    app.mkdir()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)  # no --system-site-packages
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"
    steps = dockerfile_install_steps()
    assert any("pip install" in args[0] for kind, args in steps if kind == "RUN")
    for kind, args in steps:
        if kind == "COPY":
            *sources, target = args
            for source in sources:  # Docker semantics: a folder's contents into the target folder, files into it
                src, dst = REPO / source, app / target
                if src.is_dir():
                    shutil.copytree(src, dst, dirs_exist_ok=True, ignore=shutil.ignore_patterns("__pycache__"))
                else:
                    if target.endswith("/"):  # a folder, created when missing
                        dst.mkdir(parents=True, exist_ok=True)
                    shutil.copy(src, dst)
        else:
            assert kind == "RUN", kind
            subprocess.run(["bash", "-c", args[0]], cwd=app, env=env, check=True, capture_output=True, timeout=600)

    python, kneecast = venv / "bin" / "python", venv / "bin" / "kneecast"
    installed = {p["name"].lower().replace("_", "-"): p["version"] for p in json.loads(subprocess.run(
        [str(python), "-m", "pip", "list", "--format", "json"], env=env, capture_output=True, text=True, check=True).stdout)}  # fmt: skip
    locked = dict(re.findall(r"^([a-z0-9.-]+)==(\S+)", (REPO / "deploy" / "requirements.lock").read_text(), flags=re.MULTILINE))
    assert locked and {name: installed.get(name) for name in locked} == locked  # the image runs what the lock pins
    no_torch = subprocess.run([str(python), "-c", "import torch"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert no_torch.returncode != 0 and "No module named 'torch'" in no_torch.stderr
    for package in ("training", "export", "loadtest"):  # not in the image
        absent = subprocess.run([str(python), "-c", f"import kneecast.{package}"], cwd=tmp_path, env=env, capture_output=True)
        assert absent.returncode != 0, package
    commands = listed_commands(kneecast, tmp_path, env)
    assert {"serve", "replay"} <= commands and not commands & {"train", "experiment", "export", "model", "bench", "loadtest"}

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [str(venv / "bin" / "kneecast"), "serve", "--port", str(port), "--model-repository", str(MODELS), "--warmup-runs", "1"],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        wait_ready(url, server)
        body = (REPO / "clients" / "examples" / "windows.json").read_bytes()
        request = urllib.request.Request(f"{url}/predict", data=body, headers={"Content-Type": "application/json"})
        answer = json.loads(urllib.request.urlopen(request, timeout=10).read())
        assert len(answer["predictions"]) == len(json.loads(body)["windows"])
        modules = subprocess.run([str(python), "-c", "import kneecast.service.app, sys; print('torch' in sys.modules)"],
                                 cwd=tmp_path, env=env, capture_output=True, text=True, check=True)  # fmt: skip
        assert modules.stdout.strip() == "False"

        # replay without matplotlib: said before streaming, the CSV written, no traceback
        replay = subprocess.run([str(kneecast), "replay", "synthetic", "--seconds", "3", "--url", f"ws://127.0.0.1:{port}/v1/stream",
                                 "--out", str(tmp_path / "replay")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
        assert replay.returncode == 0, replay.stderr
        assert "pip install 'kneecast[tools]'" in replay.stdout and "Traceback" not in replay.stderr
        assert replay.stdout.index("kneecast[tools]") < replay.stdout.index("frames sent")  # before streaming
        rows = [line for line in (tmp_path / "replay" / "forecasts.csv").read_text().splitlines() if not line.startswith("#")]
        assert len(rows) > 100 and not (tmp_path / "replay" / "forecasts.png").exists()
    finally:
        server.terminate()
        server.wait(timeout=30)
    # uvicorn re-raises the SIGTERM it handled once shutdown is done, hence -15 rather than 0
    assert server.returncode in (0, -signal.SIGTERM) and "Application shutdown complete" in server.stdout.read()

    # The full checkout in the same venv, without extras (what `make serve`'s venv holds): the
    # packages are there, torch, matplotlib, hdrhistogram, pylsl and rclpy are not, so their commands are hidden.
    full = tmp_path / "full"
    for folder in ("kneecast", "gait", "training", "export", "service", "clients", "loadtest", "lsl", "ros2"):
        shutil.copytree(REPO / folder, full / folder, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(REPO / name, full / name)
    subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--no-compile", "--quiet", str(full)],
                   cwd=tmp_path, env=env, check=True, capture_output=True, timeout=600)  # fmt: skip
    subprocess.run([str(python), "-c", "import kneecast.training.cli, kneecast.loadtest.cli"], cwd=tmp_path, env=env, check=True)
    commands = listed_commands(kneecast, tmp_path, env)
    assert {"serve", "replay", "synth"} <= commands and not commands & {"train", "experiment", "export", "model", "bench", "loadtest"}
    assert not commands & {"lsl", "lsl-replay", "lsl-bench", "ros2", "ros2-replay", "ros2-bench"}  # pylsl, rclpy not installed
    for command, extra in (("train", "train"), ("bench", "train"), ("loadtest", "tools"), ("lsl", "lsl"), ("ros2", "ros2")):
        refused = subprocess.run([str(kneecast), command, "--out", "x"], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert refused.returncode == 2 and f"pip install 'kneecast[{extra}]'" in refused.stderr and "Traceback" not in refused.stderr


def test_refuses_to_start_on_a_broken_model(tmp_path):
    broken = tmp_path / "models"
    shutil.copytree(MODELS / "focalgatednet", broken / "focalgatednet")
    version = sorted((broken / "focalgatednet").iterdir())[-1]
    onnx_file = version / json.loads((version / "manifest.json").read_text())["files"]["fp32"]["path"]
    onnx_file.write_bytes(onnx_file.read_bytes()[:1000])  # truncated
    run = subprocess.run([sys.executable, "-m", "kneecast", "serve", "--port", str(free_port()), "--model-repository", str(broken)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert run.returncode == 2
    assert "refusing to start" in run.stderr and str(onnx_file) in run.stderr and "truncated" in run.stderr
    assert "Uvicorn running" not in run.stderr

    run = subprocess.run([sys.executable, "-m", "kneecast", "serve", "--model-repository", str(tmp_path / "nowhere")],
                         cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert run.returncode == 2 and "does not exist" in run.stderr
