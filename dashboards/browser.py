"""Open a report page in a real headless Chromium and read back what the page says about itself.

The page's own script (``dashboards.html``) writes into ``#image-check``, after ``load``, how many
figures it has and how many decoded; Chromium's ``--dump-dom`` returns the DOM as it is then. This is
how the tests (and anyone) check that a report renders with every figure, without a display.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--virtual-time-budget=5000",
    "--dump-dom",
)


@dataclass(frozen=True)
class PageCheck:
    """What the rendered page reported."""

    total: int
    """``<img>`` elements on the page."""
    loaded: int
    """Of those, how many decoded (``complete && naturalWidth > 0``)."""
    titles: list[str]
    """Alt texts (the figure titles) of the loaded images, in page order."""
    failed: list[str]
    """Alt texts of the images that did not load."""
    text: str
    """The page's visible text after its scripts ran."""


class _Reader(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.check: dict[str, str | None] | None = None
        self.chunks: list[str] = []
        self._skip = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag in ("script", "style"):
            self._skip += 1
        if dict(attrs).get("id") == "image-check":
            self.check = dict(attrs)

    def handle_endtag(self, tag: str) -> None:
        if tag in ("script", "style") and self._skip:
            self._skip -= 1

    def handle_data(self, data: str) -> None:
        if not self._skip:
            self.chunks.append(data)


def chromium() -> str:
    found = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if not found:
        raise FileNotFoundError("no chromium at /usr/bin/chromium or on PATH (apt-get install chromium)")
    return found


def check_page(path: Path, *, timeout_s: float = 60.0) -> PageCheck:
    """Render ``path`` headless and return what its ``#image-check`` says; ``ValueError`` if the page
    has no such element or its script did not run."""
    path = Path(path).resolve()
    with tempfile.TemporaryDirectory(prefix="ablations-chromium-") as profile:
        done = subprocess.run(
            [chromium(), *_FLAGS, f"--user-data-dir={profile}", path.as_uri()],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    if done.returncode != 0 or not done.stdout.strip():
        raise ValueError(f"chromium could not render {path} (exit {done.returncode}): {done.stderr[-2000:]}")
    reader = _Reader()
    reader.feed(done.stdout)
    check = reader.check
    if check is None or not check.get("data-total"):
        raise ValueError(f"{path}: no #image-check filled in by the page's script")
    return PageCheck(
        total=int(check["data-total"] or 0),
        loaded=int(check.get("data-loaded") or 0),
        titles=json.loads(check.get("data-titles") or "[]"),
        failed=json.loads(check.get("data-failed") or "[]"),
        text=" ".join(" ".join(reader.chunks).split()),
    )
