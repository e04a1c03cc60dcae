"""The system's headless Chromium for the tests and docs/img/make_serve_page.py: one
definition of where it is and how it is started (never a browser playwright downloads)."""

import os
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")  # Debian's package (.ci/run installs it)
BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


def open_browser(playwright, profile: Path, **options):
    """A persistent browser context of :data:`CHROMIUM` in the fresh profile folder
    ``profile``; ``options`` go to ``launch_persistent_context`` (e.g. ``viewport``).
    RuntimeError when Chromium is not installed."""
    if not CHROMIUM.exists():
        raise RuntimeError(f"no {CHROMIUM}: apt-get install chromium")
    return playwright.chromium.launch_persistent_context(
        profile, executable_path=str(CHROMIUM), headless=True, args=BROWSER_FLAGS, **options)


def skip_or_fail_without_chromium(pytest) -> None:
    """Skip a test where Chromium is not installed, except in CI (where it must be)."""
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing: .ci/run installs Debian's chromium")
        pytest.skip(f"no {CHROMIUM} (apt-get install chromium)")
