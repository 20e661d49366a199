"""Headless Chromium for the browser tests: Debian's ``chromium`` and ``chromium-driver``
(.ci/run installs them), driven by selenium.

The flags keep Chromium from opening connections of its own (component updates, sync,
background networking, QUIC): on a closed network those are refused, many at a time, and
slow every page down. Each browser gets a fresh profile folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-dev-shm-usage", "--autoplay-policy=no-user-gesture-required",
)  # fmt: skip
WINDOW = (1400, 1000)


def missing() -> str | None:
    """Why no browser test can run here, or None when Chromium and its driver are there."""
    for path in (CHROMIUM, CHROMEDRIVER):
        if not os.access(path, os.X_OK):
            return f"{path} missing: apt-get install chromium chromium-driver (.ci/run does)"
    return None


@contextlib.contextmanager
def chromium(page_load_timeout_s: float = 120) -> Iterator:
    """A headless Chromium (selenium WebDriver) whose console log ``console`` reads."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="drivecast-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={WINDOW[0]},{WINDOW[1]}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    try:
        driver.set_page_load_timeout(page_load_timeout_s)
        driver.set_script_timeout(page_load_timeout_s)
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def console(driver) -> list[dict]:
    """The browser console's entries since the last call (level, message, source)."""
    return driver.get_log("browser")


def errors(entries: list[dict]) -> list[str]:
    """The messages of the console's errors."""
    return [e["message"] for e in entries if e["level"] == "SEVERE"]
