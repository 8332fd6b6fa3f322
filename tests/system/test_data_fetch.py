"""`kneecast data fetch biomechzoo DIR` against a real HTTP server on 127.0.0.1 that mirrors the public
repository's layout (`<commit>/<path>`) from the copies in ../shared: every file arrives and is checked,
a second fetch downloads nothing, and a file whose bytes differ is refused, naming it and what was tried."""

from __future__ import annotations

import functools
import http.server
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from kneecast.gait.fetch import load_dataset, sha256
from tests.common import BIOMECHZOO, REPO

pytestmark = pytest.mark.skipif(not BIOMECHZOO.exists(), reason="real data ../shared/data/real/biomechzoo not present")


@pytest.fixture()
def mirror(tmp_path):
    """The data set's files under the commit that holds them: the first five under the second commit,
    so the fetch must try the commits in order."""
    dataset = load_dataset("biomechzoo")
    root = tmp_path / "mirror"
    for i, entry in enumerate(dataset["files"]):
        place = root / dataset["commits"][1 if i < 5 else 0] / entry["path"]
        place.parent.mkdir(parents=True, exist_ok=True)
        place.symlink_to((BIOMECHZOO / entry["name"]).resolve())
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield root, f"http://127.0.0.1:{server.server_address[1]}", dataset
    server.shutdown()


def fetch(out: Path, base: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kneecast", "data", "fetch", *extra, "biomechzoo", str(out), "--base-url", base],
                          capture_output=True, text=True, timeout=300)


def test_fetch_downloads_checks_and_keeps_what_is_already_right(mirror, tmp_path):
    _, base, dataset = mirror
    out = tmp_path / "data"
    first = fetch(out, base)
    assert first.returncode == 0, first.stderr
    assert "45 files" in first.stdout and "45 downloaded" in first.stdout and "--format biomechzoo" in first.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(e["name"] for e in dataset["files"])
    assert all(sha256(out / e["name"]) == e["sha256"] for e in dataset["files"])
    again = fetch(out, base)
    assert again.returncode == 0 and "0 downloaded, 45 already there" in again.stdout


def test_a_file_whose_bytes_differ_is_refused_naming_it(mirror, tmp_path):
    root, base, dataset = mirror
    entry = dataset["files"][10]
    for commit in dataset["commits"]:
        place = root / commit / entry["path"]
        place.unlink(missing_ok=True)
        place.parent.mkdir(parents=True, exist_ok=True)
        place.write_bytes(b"not the recording")
    out = tmp_path / "data"
    result = fetch(out, base)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert f"{entry['name']}: no source gave the sha256 the project lists ({entry['sha256']})" in result.stderr
    assert result.stderr.count(" -> ") == len(dataset["commits"])  # every commit tried, each with what it gave
    assert not (out / entry["name"]).exists() and not list(out.glob("*.part"))
    assert len(list(out.glob("*.c3d"))) == 10  # the files before it arrived and stay


def test_an_unknown_data_set_is_named():
    result = subprocess.run([sys.executable, "-m", "kneecast", "data", "fetch", "biomechzo", "x"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode != 0 and "'biomechzo': no such data set (known: biomechzoo)" in result.stderr
    assert json.loads((REPO / "gait" / "datasets" / "biomechzoo.json").read_text())["format"] == "biomechzoo"
