"""Screenshots of a page in headless Chromium (software WebGL), for tests and docs.

meshcat's ``Visualizer.get_image()`` asks an open browser for its canvas;
these work without one, on a live server's URL or a recording's file (with a
``#t=SECONDS`` fragment to open it paused at that time).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from taskqp.errors import VizError

__all__ = ["find_chromium", "screenshot"]

def find_chromium() -> str | None:
    """Path of a Chromium/Chrome binary, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable",
                 "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot(
    page: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    width: int = 800,
    height: int = 600,
    budget_ms: int = 5000,
    timeout: float = 120.0,
    chromium: str | None = None,
) -> Path:
    """Render a page (an ``http://`` URL or an HTML file, optionally with a
    ``#t=SECONDS`` fragment for recordings) in headless Chromium with
    software WebGL and save a PNG screenshot; returns its path.

    ``budget_ms`` is the virtual time the page gets before the capture
    (recordings play their animation in it).
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise VizError("no chromium binary found (Debian: apt-get install chromium)")
    text = os.fspath(page)
    if "://" in text:
        url = text
    else:
        file, sep, fragment = text.partition("#")
        url = Path(file).resolve().as_uri() + sep + fragment
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    with tempfile.TemporaryDirectory(prefix="taskqp-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run", "--hide-scrollbars",
               f"--user-data-dir={profile}", f"--virtual-time-budget={int(budget_ms)}",
               f"--window-size={int(width)},{int(height)}", f"--screenshot={out}", url]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise VizError(f"chromium did not finish within {timeout:g} s") from None
    if not out.is_file():
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise VizError(f"chromium wrote no screenshot (exit {proc.returncode}): {tail}")
    return out
