"""``needle-console bench ui-response``: how fast the console in a real browser reacts to a button while the
real procedure tracks on the simulated suite (issue 8: button to reaction under 200 ms while tracking).

The console is built as ``serve`` builds it (the simulated suite in its own process, reached over Access-i
and OpenIGTLink), the pre-op steps are sent to the worker directly, and once tracking runs a headless
chromium (Playwright, software WebGL) clicks **Pause** and **Resume tracking** ``clicks`` times at random
moments. Per click, on the browser's clock (a MutationObserver, so the DOM change, not its paint):

* ``ack_ms`` — until the acknowledgement ("Pause requested …") is in the page;
* ``state_ms`` — until the state badge shows the new state (PAUSED / TRACKING);
* ``to_server_ms`` — until the server's click callback ran;
* ``worker_ms`` — from the server's callback to the worker's state change (a robot motion under way is
  finished first: ``robot_moving`` says whether one was).

Last, **EMERGENCY STOP** is clicked once per run (the procedure running, or just ended) (``emergency_state_ms``:
until the badge shows EMERGENCY; ``emergency_click_to_worker_ms``: from the click to the worker's state change;
the worst run's).

Per run the page is watched for lost WebGL contexts, script errors, frames that came > 1 s after being asked for
(``frame_stalls``), > 1 s gaps of its main thread (``main_thread_stalls``) and the console's own "DISPLAY NOT
UPDATING" warning shown (``stale_warnings``), counted from the first click (the run's lists have them all);
``stale_badge_clicks`` counts clicks whose badge came more than 5 s after the worker's state change (the page
applied nothing meanwhile).

KEY=VALUE extras: ``clicks`` (24; 4 with ``--quick``: per run, as far as the procedure lasts), ``runs`` (1:
procedures one after the other, each on a fresh suite and console, their clicks pooled), ``scene_hz`` (the
console's ``scene_stream_hz``), ``width`` / ``height`` (1600 × 1000), ``settle_ms`` (6000: the least the page
settles after tracking starts before the first click; then until its frames come within 60 ms again,
``page_settle_ms``), ``scenario`` (a scenario file). Needs Playwright and chromium (as the browser tests do);
says so if either is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import random
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from console.bench.procedure_runs import extra_options
from console.browser import BrowserMissingError, chromium_path, launched_chromium, timed_click
from console.headless import guided_requests
from console.scenario import load_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev

from .app import ConsoleApp

_ACK = "#ui-ack[data-ack='{}']"
_STATE = "#worker-state[data-state='{}']"


class _Watch:
    """Worker subscriber: state changes with their time, and whether the robot is moving."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.changes: list[tuple[str, float]] = []
        self.moving = False
        self.estimates = 0

    def __call__(self, e: ev.Event) -> None:
        with self.lock:
            if isinstance(e, ev.StateChanged):
                self.changes.append((e.new, e.t_unix_s))
            elif isinstance(e, ev.JointState):
                self.moving = bool(e.moving)
            elif isinstance(e, ev.NeedleEstimate):
                self.estimates += 1

    def change_after(self, state: str, t_unix_s: float) -> float | None:
        with self.lock:
            return next((t for s, t in self.changes if s == state and t >= t_unix_s), None)


def _stats(values: list[float]) -> dict[str, float | None]:
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if a.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _wait(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench ui-response: {what} not within {timeout_s:.0f} s")
        time.sleep(0.05)


_PAGE_WATCH_JS = """(() => {
  const w = window;
  w.__needleWatch = {contextLost: [], frameStalls: [], mainStalls: []};
  w.addEventListener('webglcontextlost', () => w.__needleWatch.contextLost.push(Date.now()), true);
  let last = performance.now();
  setInterval(() => {
    const now = performance.now();
    if (now - last > STALL_MS) w.__needleWatch.mainStalls.push([Date.now(), Math.round(now - last)]);
    last = now;
  }, 200);
  let pending = false;
  w.__needleWatch.probe = () => {
    if (pending) return;
    pending = true;
    const t = performance.now();
    requestAnimationFrame(() => {
      pending = false;
      const waited = performance.now() - t;
      if (waited > STALL_MS) w.__needleWatch.frameStalls.push([Date.now(), Math.round(waited)]);
    });
  };
  setInterval(w.__needleWatch.probe, 1000);
  let staleFrom = null;
  w.__needleWatch.staleWarnings = [];
  setInterval(() => {
    const el = document.querySelector('#display-live .stale-warning');
    const shown = el !== null && getComputedStyle(el).visibility === 'visible';
    if (shown && staleFrom === null) staleFrom = Date.now();
    if (!shown && staleFrom !== null) {
      w.__needleWatch.staleWarnings.push([Date.now(), Date.now() - staleFrom]);
      staleFrom = null;
    }
  }, 250);
  w.__needleWatch.openStale = () => staleFrom === null ? [] : [[Date.now(), Date.now() - staleFrom]];
})();""".replace("STALL_MS", "1000")
"""In the bench's page before viser's: lost WebGL contexts (the page then renders nothing, and viser's page
applies no message that touches the 3D scene, nor any behind it, until it is restored); frames that came more
than 1 s after they were asked for (one is asked for every second: viser's page applies a 3D batch, and every
message behind it, only in a frame); gaps of more than 1 s in the page's main thread (a 200 ms timer ran
late: the page's own scripts held it); and the times the console's own "DISPLAY NOT UPDATING" warning showed
(console.panels.status.liveness_html; polled every 250 ms). Each as [unix ms at its end, ms]."""


def page_watch(page: Any) -> dict[str, list[Any]]:
    """What :data:`_PAGE_WATCH_JS` recorded in ``page`` so far (empty lists if it was not installed)."""
    got = page.evaluate("() => { const w = window.__needleWatch; return w ? {contextLost: w.contextLost, "
                        "frameStalls: w.frameStalls, mainStalls: w.mainStalls, "
                        "staleWarnings: [...w.staleWarnings, ...w.openStale()]} : null; }")
    got = got if isinstance(got, dict) else {}
    return {"webgl_context_losses": list(got.get("contextLost", [])),
            "frame_stalls": [list(x) for x in got.get("frameStalls", [])],
            "main_thread_stalls": [list(x) for x in got.get("mainStalls", [])],
            "stale_warnings": [list(x) for x in got.get("staleWarnings", [])]}


_FRAME_LATENCY_JS = """() => new Promise(r => { const t = performance.now();
  requestAnimationFrame(() => r(performance.now() - t)); })"""


def _wait_prompt_frames(page: Any, timeout_s: float = 90.0, prompt_ms: float = 60.0, n: int = 5) -> float:
    """Wait until the page's next frame comes within ``prompt_ms`` (the median of the last ``n`` probes, 0.2 s
    apart): a frame still being drawn (the first ones of a new scene) holds every later one back. Returns the
    ms waited."""
    t0 = time.monotonic()
    lat: list[float] = []
    while time.monotonic() - t0 < timeout_s:
        lat.append(float(page.evaluate(_FRAME_LATENCY_JS)))
        if len(lat) >= n and float(np.median(lat[-n:])) < prompt_ms:
            return 1000.0 * (time.monotonic() - t0)
        page.wait_for_timeout(200)
    raise RuntimeError(f"bench ui-response: the page's frames did not come within {prompt_ms:.0f} ms "
                       f"in {timeout_s:.0f} s (last {lat[-n:]})")


@contextlib.contextmanager
def _chromium(browser: Any) -> Iterator[Any]:
    """``browser`` if one is given (a test's Playwright browser: one sync Playwright per process), else Debian's
    chromium launched for the bench (and closed after)."""
    if browser is not None:
        yield browser
        return
    try:
        with launched_chromium() as b:
            yield b
    except BrowserMissingError as exc:
        raise SystemExit(f"bench ui-response: {exc}") from None


def _one_run(chromium: Any, ex: dict[str, str], clicks: int, scene_hz: float, viewport: tuple[int, int],
             rng: random.Random) -> dict[str, Any]:
    """One procedure on a fresh simulated suite and console, clicked in a new page of ``chromium``."""
    vw, vh = viewport
    from console.commands.serve import build_procedure

    scenario = load_scenario(ex.get("scenario"))
    ns = argparse.Namespace(scanner="sim", robot="sim", scanner_ca=None, scanner_insecure=False, licence=None,
                            scenario=ex.get("scenario"), segmenter=None)
    procedure, release = build_procedure(ns)
    watch = _Watch()
    worker = ProcedureWorker(procedure)
    worker.subscribe(watch)
    worker.start()
    app = ConsoleApp(worker, scene_stream_hz=scene_hz).start()
    trials: list[dict[str, Any]] = []
    warm_ms: float | None = None
    watched: dict[str, list[Any]] = {"webgl_context_losses": [], "frame_stalls": [], "main_thread_stalls": [],
                                     "stale_warnings": []}
    emergency: dict[str, Any] | None = None
    ended_early = ""
    clicks_from_ms: float | None = None
    try:
        for req in guided_requests(scenario):
            worker.submit(req)
            if not worker.wait_until_idle(180):
                raise RuntimeError(f"bench ui-response: {req.kind} did not finish")
            if worker.state in (State.ABORTED, State.EMERGENCY):
                raise RuntimeError(f"bench ui-response: the procedure ended at {req.kind}: {worker.state.value}")
        page = chromium.new_page(viewport={"width": vw, "height": vh})
        page.add_init_script(_PAGE_WATCH_JS)
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)[:300]))
        page.on("console", lambda m: errors.append(m.text[:300]) if m.type == "error" else None)
        try:
            page.goto(app.url)
            page.locator("#worker-state").wait_for(timeout=90_000)
            page.get_by_role("tab", name="Live", exact=True).first.click()
            page.get_by_role("tab", name="Live slices", exact=True).first.click()
            _wait(lambda: watch.estimates >= 2, 120, "two needle estimates")
            # the page's first frames of the tracking scene take seconds with software WebGL (it compiles
            # its shaders and uploads its textures then): an operator has used the page for minutes before
            # pausing. At least settle_ms, then until the page's frames come promptly again.
            page.wait_for_timeout(float(ex.get("settle_ms", 6000)))
            warm_ms = _wait_prompt_frames(page)
            clicks_from_ms = 1000.0 * time.time()
            for i in range(clicks):
                kind = "pause" if i % 2 == 0 else "resume"
                if worker.state is not (State.TRACKING if kind == "pause" else State.PAUSED):
                    ended_early = worker.state.value
                    break
                label, new = ("Pause", "paused") if kind == "pause" else ("Resume tracking", "tracking")
                moving = watch.moving
                sel_ack = _ACK.format(label)
                # the procedure may end (target reached) between the check above and the click
                sel_state = ",".join(_STATE.format(st) for st in (new, "target_reached", "aborted"))
                r = timed_click(page, label, sel_ack, sel_state)
                if worker.state.is_terminal:
                    ended_early = worker.state.value
                    break
                t_server = r[sel_ack]["to_server_ms"]
                t_click = r[sel_ack]["t_click_unix_ms"]
                t_change = watch.change_after(new, (t_click or 0.0) / 1000.0)
                trials.append({"click": kind, "ack_ms": r[sel_ack]["total_ms"],
                               "state_ms": r[sel_state]["total_ms"], "to_server_ms": t_server,
                               "robot_moving": moving,
                               "worker_ms": None if t_change is None or t_click is None or t_server is None
                               else 1000.0 * t_change - (t_click + t_server)})
                if kind == "pause":
                    page.wait_for_timeout(rng.uniform(400, 900))
                else:
                    page.wait_for_timeout(rng.uniform(1200, 3000))  # let tracking run (and move) again
            if worker.state is not State.EMERGENCY:  # last, EMERGENCY STOP (reachable in every state)
                sel = _STATE.format("emergency")
                moving = watch.moving
                r = timed_click(page, "EMERGENCY STOP", sel)
                t0 = r[sel]["t_click_unix_ms"] or 0.0
                t_em = watch.change_after("emergency", t0 / 1000.0)
                emergency = {"click": "emergency", "ack_ms": None, "state_ms": r[sel]["total_ms"],
                             "to_server_ms": None, "robot_moving": moving,
                             "worker_ms": None if t_em is None else 1000.0 * t_em - t0}
        finally:
            with contextlib.suppress(Exception):
                watched = page_watch(page)
            page.close()
    finally:
        app.stop()
        worker.stop()
        release()
    return {"trials": trials, "emergency": emergency, "ended_early": ended_early, "page_settle_ms": warm_ms,
            "outcome": getattr(procedure, "outcome", None), **watched, "page_errors": errors[:20],
            "clicks_from_unix_ms": clicks_from_ms}


def run(args: argparse.Namespace, browser: Any = None) -> dict[str, Any]:
    """The bench; ``browser``: a Playwright browser to use instead of launching chromium."""
    ex = extra_options(args)
    quick = bool(getattr(args, "quick", False))
    clicks = int(ex.get("clicks", 4 if quick else 24))
    runs = int(ex.get("runs", 1))
    scene_hz = float(ex.get("scene_hz", 1.0))
    vw, vh = int(ex.get("width", 1600)), int(ex.get("height", 1000))
    if browser is None and chromium_path() is None:  # before starting anything
        raise SystemExit("bench ui-response: chromium not found (apt-get install chromium, or set NEEDLE_CHROMIUM)")
    rng = random.Random(int(getattr(args, "seed", 0)))
    trials: list[dict[str, Any]] = []
    emergencies: list[dict[str, Any]] = []
    per_run: list[dict[str, Any]] = []
    with _chromium(browser) as chromium:
        for n in range(runs):
            r = _one_run(chromium, ex, clicks, scene_hz, (vw, vh), rng)
            trials += [dict(t, run=n) for t in r.pop("trials")]
            if r["emergency"] is not None:
                emergencies.append(dict(r["emergency"], run=n))
            per_run.append({k: v for k, v in r.items() if k != "emergency"})
        browser_version = str(getattr(chromium, "version", ""))
    summary: dict[str, Any] = {"clicks": len(trials), "runs": runs, "scene_stream_hz": scene_hz,
                               "browser_version": browser_version,
                               "viewport_px": f"{vw}x{vh}",
                               "page_settle_ms_max": max((r["page_settle_ms"] or 0.0) for r in per_run)}
    for kind in ("pause", "resume"):
        rows = [t for t in trials if t["click"] == kind]
        for key in ("ack_ms", "state_ms", "to_server_ms", "worker_ms"):
            for stat, v in _stats([t[key] for t in rows]).items():
                summary[f"{kind}_{key.removesuffix('_ms')}_ms_{stat}"] = v
    acks = [t["ack_ms"] for t in trials]
    summary["ack_under_200ms_fraction"] = float(np.mean([a < 200 for a in acks])) if acks else None
    still = [t["state_ms"] for t in trials if t["click"] == "pause" and not t["robot_moving"]]
    summary["pause_state_robot_still_ms_median"] = _stats(still)["median"]
    summary["pause_clicks_robot_moving"] = sum(1 for t in trials if t["click"] == "pause" and t["robot_moving"])
    # a badge far later than the worker's state change (the page applied nothing meanwhile)
    summary["stale_badge_clicks"] = sum(1 for t in trials if t["state_ms"] is not None and t["worker_ms"] is not None
                                        and t["state_ms"] - t["worker_ms"] > 5000.0)
    summary["webgl_context_losses"] = sum(len(r["webgl_context_losses"]) for r in per_run)
    # while clicking (the page's first frames are slow: the run's lists have those too)
    for key in ("frame_stalls", "main_thread_stalls", "stale_warnings"):
        during = [ms for r in per_run for t_end, ms in r[key]
                  if r["clicks_from_unix_ms"] is not None and t_end - ms >= r["clicks_from_unix_ms"]]
        summary[key] = len(during)
        summary[f"{key}_ms_max"] = max(during, default=None)
    summary["page_errors"] = sum(len(r["page_errors"]) for r in per_run)
    summary["procedure_ended_before_all_clicks"] = [r["ended_early"] for r in per_run]
    summary["procedure_outcome"] = [r["outcome"] for r in per_run]
    if emergencies:
        trials += emergencies
        for stat, v in _stats([e["state_ms"] for e in emergencies]).items():
            summary[f"emergency_state_ms_{stat}"] = v
        for stat, v in _stats([e["worker_ms"] for e in emergencies]).items():
            summary[f"emergency_click_to_worker_ms_{stat}"] = v
        summary["emergency_state_ms"] = summary["emergency_state_ms_max"]  # the worst run's
        summary["emergency_click_to_worker_ms"] = summary["emergency_click_to_worker_ms_max"]
    return {"trials": trials, "runs": per_run, "summary": summary,
            "note": "browser clock, DOM change seen by a MutationObserver (not its paint); headless chromium with "
                    "software WebGL (SwiftShader) on the same cores as the console, the tracker and the simulator"}
