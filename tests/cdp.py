"""A real headless Chromium that a test drives: type into a page, click, read what it shows.

``dashboards.browser`` only dumps a page's DOM after its scripts ran; a page that books and cancels has to
be used. This speaks the Chrome DevTools Protocol over ``--remote-debugging-pipe`` (JSON messages ending
in NUL on file descriptors 3 and 4), so it needs nothing but the standard library and the chromium binary.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import tempfile
import time
from typing import Any

from dashboards.browser import chromium

_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-pipe",
)


class ChromiumError(RuntimeError):
    """Chromium refused a command, a page's script threw, or a condition never came true."""


class Browser:
    """``with Browser() as b: page = b.open(url)``: one headless Chromium with its own profile, in UTC
    (so a page's local times are UTC times, whatever the test machine's zone)."""

    def __init__(self, *, timeout_s: float = 30.0) -> None:
        self.timeout_s = timeout_s
        self._profile = tempfile.TemporaryDirectory(prefix="ablations-cdp-")
        to_chrome_r, self._write = os.pipe()
        self._read, from_chrome_w = os.pipe()
        # a small Python moves the pipe ends to the descriptors chromium reads (3) and writes (4) and
        # becomes chromium (a shell cannot: dash redirects only descriptors 0-9; preexec_fn is unsafe in
        # a process with threads, as a test's is)
        trampoline = (
            f"import os, sys; os.dup2({to_chrome_r}, 3); os.dup2({from_chrome_w}, 4); "
            "os.execv(sys.argv[1], sys.argv[1:])"
        )
        self._log = tempfile.TemporaryFile()
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                trampoline,
                chromium(),
                *_FLAGS,
                f"--user-data-dir={self._profile.name}",
                "about:blank",
            ],
            pass_fds=(to_chrome_r, from_chrome_w),
            env={**os.environ, "TZ": "UTC"},
            stdout=subprocess.DEVNULL,
            stderr=self._log,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._next_id, self._buffer = 0, b""

    def call(self, method: str, params: dict[str, Any] | None = None, *, session: str | None = None) -> dict[str, Any]:
        """Send one command and wait for its answer (events in between are not needed here: dropped)."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        try:
            os.write(self._write, json.dumps(message).encode() + b"\0")
        except BrokenPipeError:
            raise ChromiumError(f"{method}: chromium exited (code {self._proc.poll()}): {self._stderr()}") from None
        deadline = time.monotonic() + self.timeout_s
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next_id:
                    if "error" in reply:
                        raise ChromiumError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._read], [], [], left)[0]:
                raise ChromiumError(f"{method}: no answer from chromium within {self.timeout_s:g} s")
            chunk = os.read(self._read, 1 << 20)
            if not chunk:
                raise ChromiumError(f"{method}: chromium exited (code {self._proc.poll()}): {self._stderr()}")
            self._buffer += chunk

    def _stderr(self) -> str:
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-2000:]

    def open(self, url: str) -> Page:
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        self.call("Page.navigate", {"url": url}, session=session)
        return page

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except ChromiumError:
            pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        os.close(self._write)
        os.close(self._read)
        self._log.close()
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Page:
    """One tab: ``evaluate`` a script in it, ``wait_for`` a condition, ``fill`` and ``click`` by element id."""

    def __init__(self, browser: Browser, session: str) -> None:
        self.browser, self.session = browser, session

    def evaluate(self, expression: str) -> Any:
        result = self.browser.call(
            "Runtime.evaluate",
            {"expression": expression, "awaitPromise": True, "returnByValue": True},
            session=self.session,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            raise ChromiumError(f"{expression[:80]}: {details.get('exception', {}).get('description', details)}")
        return result["result"].get("value")

    def wait_for(self, expression: str, *, timeout_s: float = 30.0, what: str = "") -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                value = self.evaluate(expression)
            except ChromiumError:
                value = None  # e.g. the page is still loading: no document yet
            if value:
                return value
            if time.monotonic() > deadline:
                raise ChromiumError(f"timed out after {timeout_s:g} s waiting for {what or expression}")
            time.sleep(0.05)

    def fill(self, element_id: str, value: str) -> None:
        """Set a field as typing would: its value, then the input and change events."""
        self.evaluate(
            f"(() => {{ const e = document.getElementById({json.dumps(element_id)}); "
            f"e.value = {json.dumps(value)}; e.dispatchEvent(new Event('input', {{bubbles: true}})); "
            f"e.dispatchEvent(new Event('change', {{bubbles: true}})); }})()"
        )

    def click(self, selector: str) -> None:
        self.evaluate(f"document.querySelector({json.dumps(selector)}).click()")

    def text(self, selector: str) -> str:
        return self.evaluate(f"document.querySelector({json.dumps(selector)}).textContent") or ""
