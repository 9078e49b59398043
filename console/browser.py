"""A real browser for the console's measurements and browser tests: Debian's chromium driven by Playwright
(a development dependency, imported only when used), software WebGL through SwiftShader; and a click
timed inside the page.

No viser here; nothing in the console's runtime path imports this module.
"""

from __future__ import annotations

import os
import shutil
from typing import Any

CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run"]


def chromium_path() -> str | None:
    """Debian's chromium (``NEEDLE_CHROMIUM`` overrides), or None if it is not installed."""
    p = os.environ.get("NEEDLE_CHROMIUM", "/usr/bin/chromium")
    return p if (os.path.exists(p) or shutil.which(p)) else None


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
