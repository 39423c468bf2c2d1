"""The HTML pages as a person sees them: opened in headless Chromium, every figure loads, the
browser's console stays clean, and a screenshot is kept beside each page.

The pages are those `symslide reproduce --quick` writes: its index, the gain-synthesis report
(``synthesis/index.html``) and the model-gap report (``discrepancy/index.html``). Chromium and ChromeDriver are Debian's
packages (``chromium``, ``chromium-driver``; `.ci/run` installs them). Without them the test is
skipped on a developer's machine and fails in CI, where a skip would hide the check.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def _browser_or_skip():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).is_file()]
    try:
        from selenium import webdriver  # noqa: F401
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        message = f"no browser for the page tests: {missing} (Debian: apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def browser():
    _browser_or_skip()
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,900", "--hide-scrollbars"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory) -> Path:
    _browser_or_skip()
    out = tmp_path_factory.mktemp("pages") / "reproduce"
    proc = subprocess.run([sys.executable, "-m", "symslide.cli", "reproduce", "--out", str(out), "--quick"],
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def look(driver, page: Path) -> dict:
    """Open `page`, scroll it whole, and return its images, console messages and a full screenshot."""
    driver.get_log("browser")  # drop what an earlier page left
    driver.get(page.resolve().as_uri())
    driver.execute_script("window.scrollTo(0, document.body.scrollHeight); window.scrollTo(0, 0);")
    images = driver.execute_script(
        "return Array.from(document.images).map(i => ({src: i.getAttribute('src'), "
        "loaded: i.complete && i.naturalWidth > 0, width: i.naturalWidth}));")
    height = driver.execute_script("return Math.min(document.documentElement.scrollHeight, 16000);")
    driver.set_window_size(1280, max(900, int(height)))
    shot = page.with_name(page.stem + ".screenshot.png")
    driver.save_screenshot(str(shot))
    driver.set_window_size(1280, 900)
    return {"images": images, "console": driver.get_log("browser"), "screenshot": shot}


@pytest.mark.parametrize("which", ["index", "synthesis", "discrepancy"])
def test_page_loads_every_figure_without_console_errors(browser, reproduced, which):
    page = reproduced / "index.html" if which == "index" else reproduced / which / "index.html"
    assert page.is_file(), f"{page} missing; pages: {sorted(p.name for p in reproduced.rglob('*.html'))}"
    seen = look(browser, page)
    assert seen["images"], f"{page}: no figure on the page"
    broken = [i["src"] for i in seen["images"] if not i["loaded"]]
    assert not broken, f"{page}: figures that do not load: {broken}"
    errors = [e["message"] for e in seen["console"] if e.get("level") in ("SEVERE", "ERROR")]
    assert not errors, f"{page}: console errors: {errors}"
    shot = seen["screenshot"]
    assert shot.is_file() and shot.stat().st_size > 10_000, f"{shot}: no screenshot"
    # A blank page also "loads": the screenshot must show something other than the background.
    from PIL import Image  # matplotlib's dependency

    colors = Image.open(shot).convert("L").getcolors(maxcolors=1 << 16)
    assert colors is None or len(colors) > 16, f"{shot}: the page renders as (almost) one colour"


def test_a_broken_figure_is_caught(browser, tmp_path):
    """The check itself: a page with a missing figure and a script error fails both assertions."""
    _browser_or_skip()
    page = tmp_path / "broken.html"
    page.write_text('<html><body><h1>x</h1><img src="missing.png"><script>undefinedCall();</script></body></html>')
    seen = look(browser, page)
    assert [i["loaded"] for i in seen["images"]] == [False]
    assert any(e.get("level") == "SEVERE" for e in seen["console"]), seen["console"]
