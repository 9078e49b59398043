"""A real browser for the console's measurements and browser tests: Debian's chromium driven by Playwright
(a development dependency, imported only when used), software WebGL through SwiftShader; and a click
timed inside the page.

No viser here; nothing in the console's runtime path imports this module.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from typing import Any

CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run"]


def chromium_path() -> str | None:
    """Debian's chromium (``NEEDLE_CHROMIUM`` overrides), or None if it is not installed."""
    p = os.environ.get("NEEDLE_CHROMIUM", "/usr/bin/chromium")
    return p if (os.path.exists(p) or shutil.which(p)) else None


class BrowserMissingError(RuntimeError):
    """Chromium or the playwright package is not installed."""


@contextlib.contextmanager
def launched_chromium() -> Iterator[Any]:
    """Debian's chromium, headless, under Playwright's sync API (one per process), closed on exit;
    :class:`BrowserMissingError` names what is not installed."""
    exe = chromium_path()
    if exe is None:
        raise BrowserMissingError("chromium not found (apt-get install chromium, or set NEEDLE_CHROMIUM)")
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        raise BrowserMissingError("the playwright package is not installed (pip install playwright; do not run "
                             "'playwright install': Debian's chromium is used)") from None
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


_TIMED_CLICK_JS = """([name, selectors]) => new Promise((resolve, reject) => {
  const button = [...document.querySelectorAll('button')].find(b => b.innerText.trim() === name && !b.disabled);
  if (!button) { reject(new Error('no enabled button ' + name)); return; }
  const t0 = Date.now();
  const out = {};
  const done = () => {
    for (const sel of selectors) {
      if (out[sel] !== undefined) continue;
      const el = document.querySelector(sel);
      if (!el) continue;
      const ts = el.getAttribute('data-t-server');
      out[sel] = {total_ms: Date.now() - t0, to_server_ms: ts === null ? null : parseFloat(ts) - t0,
                  t_click_unix_ms: t0};
    }
    if (Object.keys(out).length === selectors.length) { obs.disconnect(); resolve(out); }
  };
  const obs = new MutationObserver(done);
  obs.observe(document.body, {subtree: true, childList: true, attributes: true, characterData: true});
  button.click();
  setTimeout(() => { obs.disconnect(); reject(new Error('timeout waiting for ' + selectors)); }, 30000);
})"""


def timed_click(page: Any, name: str, *selectors: str) -> dict[str, dict[str, float | None]]:
    """Click button ``name`` inside the page; per selector, ``total_ms`` until it matches (browser clock, so
    Playwright's own overhead is not counted; a MutationObserver sees the DOM change, not its paint) and,
    when the element carries ``data-t-server`` (the server's unix ms at the click; same machine, same
    clock), ``to_server_ms`` from the click to the server; ``t_click_unix_ms`` is the click's own time."""
    out: dict[str, dict[str, float | None]] = page.evaluate(_TIMED_CLICK_JS, [name, list(selectors)])
    return out
