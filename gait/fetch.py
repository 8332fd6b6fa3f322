"""`kneecast data fetch NAME DIR`: a public data set's files, downloaded and checked against the project's list.

A data set is a JSON file of `gait/datasets/` naming its source (`base_url`, the `commits` of a git
host's raw-file URLs, tried in order), and every file with its path there, the name it is saved under
and its sha256. A file already in DIR with the right hash is kept; a download whose hash differs is
an error naming the file, the URLs tried and the hashes they gave, and nothing half-written stays.
`--base-url` points at a mirror laid out as `<base>/<commit>/<path>` (the tests serve one on
127.0.0.1).
"""

from __future__ import annotations

import hashlib
import json
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

DATASET_DIR = Path(__file__).with_name("datasets")
TIMEOUT_S = 60.0


def datasets() -> list[str]:
    return sorted(p.stem for p in DATASET_DIR.glob("*.json"))


def load_dataset(name: str) -> dict:
    path = DATASET_DIR / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"{name!r}: no such data set (known: {', '.join(datasets())})")
    return json.loads(path.read_text())


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _download(url: str, to: Path) -> str | None:
    """The sha256 of what `url` gave, written to `to`; None when it gave nothing (404, refused)."""
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as response, open(to, "wb") as f:
            digest = hashlib.sha256()
            for block in iter(lambda: response.read(1 << 20), b""):
                digest.update(block)
                f.write(block)
    except (urllib.error.URLError, OSError):
        to.unlink(missing_ok=True)
        return None
    return digest.hexdigest()


def fetch(name: str, out_dir: str | Path, base_url: str | None = None, log=print) -> list[Path]:
    """Every file of data set `name` in `out_dir`, each checked; ValueError on the first that cannot be."""
    dataset = load_dataset(name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = (base_url or dataset["base_url"]).rstrip("/")
    got, fetched = [], 0
    for entry in dataset["files"]:
        target = out / entry["name"]
        if target.is_file() and sha256(target) == entry["sha256"]:
            got.append(target)
            continue
        partial = target.with_name(target.name + ".part")
        tried = []
        for commit in dataset["commits"]:
            url = f"{base}/{commit}/{urllib.parse.quote(entry['path'])}"
            digest = _download(url, partial)
            tried.append(f"{url} -> {digest or 'nothing'}")
            if digest == entry["sha256"]:
                partial.replace(target)
                break
        else:
            partial.unlink(missing_ok=True)
            raise ValueError(f"{entry['name']}: no source gave the sha256 the project lists ({entry['sha256']}); tried "
                             + "; ".join(tried))
        fetched += 1
        got.append(target)
    log(f"{name}: {len(got)} files in {out} ({fetched} downloaded, {len(got) - fetched} already there), every sha256 checked; "
        f"read them with --format {dataset['format']}")
    return got
