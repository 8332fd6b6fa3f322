"""Headless Chromium playing the live page (`/ui/`), driven over the DevTools protocol.

The one browser driver of tests/service/test_ui.py and `kneecast loadtest --page`: it loads the page, enters
the token, presses play and reads the page's own state (`window.kneecast.snapshot()`) and a screenshot.
It needs the Debian package `chromium` (`make system-packages`); nothing here is used by the serving path.
"""

from __future__ import annotations

import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import websockets

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    return next((path for name in BROWSERS if (path := shutil.which(name))), None)


class Chromium:
    """One headless browser with one page; `await call(method, **params)` sends a DevTools command."""

    def __init__(self, binary: str, width: int = 1280, height: int = 900):
        self.binary, self.size = binary, (width, height)
        # Chromium's helper processes can still write to the profile after the browser exits: a
        # leftover temporary folder is harmless, a cleanup race failing the caller is not.
        self.profile = tempfile.TemporaryDirectory(prefix="kneecast-chromium-", ignore_cleanup_errors=True)
        self.process: subprocess.Popen | None = None
        self.ws = None
        self.next_id = 0
        self.page_errors: list[str] = []  # uncaught exceptions and console.error lines: a test reports them

    async def __aenter__(self) -> "Chromium":
        width, height = self.size
        self.process = subprocess.Popen(
            [self.binary, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile.name}", f"--window-size={width},{height}",
             # a hidden page's timers would be throttled: the page must keep its 1 kHz schedule
             "--disable-background-timer-throttling", "--disable-renderer-backgrounding", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        port = await self._devtools_port()
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        page = next(t for t in targets if t["type"] == "page")
        self.ws = await websockets.connect(page["webSocketDebuggerUrl"], max_size=64 << 20)
        await self.call("Page.enable")
        await self.call("Runtime.enable")
        await self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        return self

    async def _devtools_port(self, timeout_s: float = 30.0) -> int:
        active = Path(self.profile.name) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while not active.exists() or not active.read_text().strip():
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{self.binary} did not open its DevTools port (exit code {self.process.poll()})")
            await asyncio.sleep(0.1)
        return int(active.read_text().split()[0])

    async def __aexit__(self, *exc) -> None:
        if self.ws is not None:
            await self.ws.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.profile.cleanup()

    async def call(self, method: str, **params):
        self.next_id += 1
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(await self.ws.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self._note_event(message)

    def _note_event(self, event: dict) -> None:
        if event.get("method") == "Runtime.exceptionThrown":
            self.page_errors.append(event["params"]["exceptionDetails"].get("exception", {}).get("description", str(event)))
        elif event.get("method") == "Runtime.consoleAPICalled" and event["params"]["type"] == "error":
            self.page_errors.append(" ".join(str(a.get("value", a.get("description"))) for a in event["params"]["args"]))

    async def evaluate(self, expression: str):
        """The value of a JS expression in the page (promises awaited)."""
        result = await self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:80]}: {result['exceptionDetails']}")
        return result["result"].get("value")

    async def goto(self, url: str) -> None:
        await self.call("Page.navigate", url=url)
        await self.wait_for("document.readyState === 'complete' && !!window.kneecast")

    async def wait_for(self, expression: str, timeout_s: float = 30.0, poll_s: float = 0.2):
        deadline = time.monotonic() + timeout_s
        while not (value := await self.evaluate(expression)):
            if time.monotonic() > deadline:
                raise TimeoutError(f"page: {expression!r} still false after {timeout_s:g} s; page errors: {self.page_errors}")
            await asyncio.sleep(poll_s)
        return value

    async def screenshot(self) -> bytes:
        return base64.b64decode((await self.call("Page.captureScreenshot", format="png"))["data"])


async def open_page(browser: Chromium, base_url: str, token: str | None, fields: dict | None = None) -> None:
    """Load /ui/, fill the form (`fields`: element id -> value), enter the token and list the models."""
    await browser.goto(f"{base_url}/ui/")
    fields = {"token": token or "", **(fields or {})}
    await browser.evaluate(f"Object.entries({json.dumps(fields)}).forEach(([id, v]) => document.getElementById(id).value = v)")
    await browser.evaluate("window.kneecast.loadModels()")
    await browser.wait_for("document.getElementById('model').options.length > 0")


def chromium_binary(chromium: str | None) -> str:
    binary = chromium or find_chromium()
    if binary is None:
        raise RuntimeError(f"no Chromium found (looked for {', '.join(BROWSERS)}); `make system-packages` installs it")
    return binary


async def finished_page(browser: Chromium, timeout_s: float) -> tuple[dict, bytes, list[str]]:
    """Wait for the page to finish; (its snapshot, a PNG screenshot, its errors)."""
    await browser.wait_for("window.kneecast.snapshot().mode === 'done'", timeout_s=timeout_s, poll_s=0.5)
    await asyncio.sleep(0.5)  # a few animation frames with the final figures
    return await browser.evaluate("window.kneecast.snapshot()"), await browser.screenshot(), browser.page_errors


async def play_page(base_url: str, token: str | None = None, seconds: float = 5.0, mode: str = "levelground",
                    horizons_ms: str = "20,60,100", chromium: str | None = None) -> tuple[dict, bytes, list[str]]:
    """Play `seconds` of a synthetic recording to its end: (the page's snapshot, a screenshot, its errors)."""
    async with Chromium(chromium_binary(chromium)) as browser:
        await open_page(browser, base_url, token, {"recording": mode, "seconds": str(seconds), "horizons": horizons_ms})
        await browser.evaluate("document.getElementById('play').click()")
        return await finished_page(browser, seconds + 60)


async def watch_page(base_url: str, session_id: str, token: str | None = None, chromium: str | None = None,
                     timeout_s: float = 60.0) -> tuple[dict, bytes, list[str]]:
    """Watch an open session from the page's session list until it ends."""
    async with Chromium(chromium_binary(chromium)) as browser:
        await open_page(browser, base_url, token)
        await browser.evaluate("document.getElementById('refresh-sessions').click()")
        watch = f"[...document.querySelectorAll('#session-rows tr')].find(r => r.cells[0].textContent === {json.dumps(session_id)})"
        await browser.wait_for(f"!!{watch}")
        await browser.evaluate(f"{watch}.querySelector('button').click()")
        await browser.wait_for("window.kneecast.snapshot().mode === 'observing'")
        return await finished_page(browser, timeout_s)
