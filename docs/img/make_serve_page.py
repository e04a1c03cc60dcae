"""Make the README's picture of the service's page, ``docs/img/serve_page.png``: ``python -m
experiments.serve`` of the shipped ``cornell`` model, its page at ``/`` in headless Chromium
(Debian's package, as the tests use it), an embedded Cornell image picked, the page as a
person then sees it.

    python docs/img/make_serve_page.py               # rewrites docs/img/serve_page.png
    python docs/img/make_serve_page.py --out x.png   # somewhere else

Needs the extras ``serve`` and ``dev`` (aiohttp, playwright) and ``/usr/bin/chromium``. Run it
again after the page or the shipped model changes. The image, ``pcd0119r.png`` of
``graspformer_jax/assets/cornell_mini``, is the README's predict picture's.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from browser import open_browser  # noqa: E402  (tests/browser.py: the system's Chromium)

IMAGE = ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" / "pcd0119r.png"
OUT = Path(__file__).resolve().parent / "serve_page.png"
VIEWPORT = {"width": 1100, "height": 900}


def start_service() -> tuple[subprocess.Popen, str]:
    """The service of the shipped cornell model on a free port; ``(process, URL)``."""
    proc = subprocess.Popen([sys.executable, "-m", "experiments.serve", "--port", "0"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    for line in proc.stdout:
        if line.startswith("ready: "):
            return proc, line.split()[1]
    raise SystemExit(f"error: the service did not start (exit {proc.wait()})")


def screenshot(url: str, out: Path) -> None:
    """The page with :data:`IMAGE` picked, as a PNG at ``out``."""
    from playwright.sync_api import sync_playwright  # the extra 'dev'

    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = open_browser(pw, Path(profile), viewport=VIEWPORT)
        try:
            page = context.new_page()
            page.goto(f"{url}/")
            page.wait_for_function("() => document.getElementById('model-name').textContent"
                                   " !== '…'")
            page.set_input_files("#file", str(IMAGE))
            page.wait_for_selector("#result:not([hidden])")
            page.screenshot(path=str(out), full_page=True)
        finally:
            context.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python docs/img/make_serve_page.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(OUT), help="PNG to write (default: %(default)s)")
    args = parser.parse_args(argv)
    proc, url = start_service()
    try:
        screenshot(url, Path(args.out))
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
