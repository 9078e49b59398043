"""Top of the main panel: the worker state, the guided steps (done / current / not yet, and why), and the
connection summary. Always visible, above the tabs."""

from __future__ import annotations

import time

from console.ui.model import Snapshot
from console.worker import GUIDED_STEPS, State, refusal_reason

from .base import PanelContext, esc

#: Guided step → (operator label, the request that reaches it, its button / shortcut).
STEP_ACTIONS: dict[State, tuple[str, str, str]] = {
    State.CONNECTED: ("Connect scanner and robot", "Connect", "Connect"),
    State.VOLUME_ACQUIRED: ("Acquire the pre-op 3D volume", "AcquireVolume", "Acquire volume"),
    State.REGISTERED: ("Register the robot (fiducials)", "Register", "Register robot"),
    State.TARGET_SET: ("Choose the target (click a slice plane)", "SetTarget", "Confirm target"),
    State.PLANNED: ("Plan the trajectory (IK, reachability)", "Plan", "Plan trajectory"),
    State.ALIGNED: ("Move the robot to the plan", "Move", "Move robot"),
    State.INSERTED: ("Initial 10 mm insertion", "InitialInsert", "Insert 10 mm"),
    State.TRACKING: ("Track the needle to the target", "StartTracking", "Start tracking"),
    State.TARGET_REACHED: ("Target reached", "", ""),
}

STATE_COLOURS: dict[State, str] = {
    State.IDLE: "#6e7681", State.CONNECTED: "#1f6feb", State.VOLUME_ACQUIRED: "#1f6feb",
    State.REGISTERED: "#1f6feb", State.TARGET_SET: "#1f6feb", State.PLANNED: "#1f6feb", State.ALIGNED: "#1f6feb",
    State.INSERTED: "#8957e5", State.TRACKING: "#2ea043", State.PAUSED: "#d29922",
    State.TARGET_REACHED: "#2ea043", State.ABORTED: "#da3633", State.EMERGENCY: "#da3633",
}


#: A display that has not been refreshed for this long says so (the server refreshes its liveness line every
#: second; three missed refreshes are not a slow frame).
STALE_AFTER_S = 3.0

_STALE_CSS = "<style>@keyframes needle-stale{from{visibility:hidden;opacity:0}to{visibility:visible;opacity:1}}</style>"


def liveness_html(now_unix_s: float, beat: int) -> str:
    """The line under the state badge that proves this page is being updated.

    The server sends it anew every second. The page replaces its DOM each time, which restarts a pure-CSS
    animation whose delay is :data:`STALE_AFTER_S`. If the page stops applying the server's messages (the
    server or its refresh hung, the network stalled, or the page is stuck behind a 3D frame it cannot draw),
    nothing restarts it, and a red "DISPLAY NOT UPDATING" warning appears with the time of the last update.
    Nothing runs in the page but CSS: viser lets a console add no scripts.
    """
    clock = time.strftime("%H:%M:%S", time.localtime(now_unix_s))
    # over what lies below it (no layout shift) and letting clicks through to it (EMERGENCY among them)
    warn = (f"<div class='stale-warning' style='position:absolute;top:100%;left:0;right:0;z-index:20;"
            f"pointer-events:none;visibility:hidden;opacity:0;"
            f"animation:needle-stale 0.01s linear {STALE_AFTER_S:g}s forwards'>"
            f"<div style='background:#da3633;color:white;font-weight:700;padding:6px 10px;border-radius:6px;"
            f"margin-top:4px'>DISPLAY NOT UPDATING since {clock}<div style='font-weight:400;font-size:11px'>"
            f"What this page shows may be out of date: do not act on it; reload the page. Its buttons "
            f"(EMERGENCY STOP too) still reach the console if the console is running.</div></div></div>")
    return (f"{_STALE_CSS}<div id='display-live' data-beat='{beat}' data-server-time='{now_unix_s:.3f}' "
            f"style='position:relative;font-size:10px;color:#6e7681;margin-top:2px'>"
            f"display live · server {clock}{warn}</div>")


def step_index(state: State) -> int:
    """Position of ``state`` in the guided flow (PAUSED counts as TRACKING; -1 when off the flow)."""
    s = State.TRACKING if state is State.PAUSED else state
    return GUIDED_STEPS.index(s) if s in GUIDED_STEPS else -1


def steps_html(state: State) -> str:
    """The guided steps as an HTML list: ✓ done, ▶ next (with what to do), ✗ not yet (with why)."""
    cur = step_index(state)
    rows = []
    shown_next = False
    for n, s in enumerate(GUIDED_STEPS[1:], start=1):
        label, kind, button = STEP_ACTIONS[s]
        if cur >= n and state not in (State.ABORTED, State.EMERGENCY):
            mark, colour, extra = "✓", "#3fb950", ""
        elif not shown_next and kind and refusal_reason(kind, state) is None:
            shown_next = True
            mark, colour, extra = "▶", "#58a6ff", f" — press <b>{esc(button)}</b>"
        else:
            why = refusal_reason(kind, state) if kind else None
            mark, colour = "·", "#6e7681"
            extra = f"<div style='color:#8b949e;font-size:11px;margin-left:18px'>{esc(_short(why))}</div>" if (
                why and n == cur + 2) else ""
        rows.append(f"<div class='step' data-step='{s.value}' style='color:{colour};font-size:12px'>"
                    f"<span style='display:inline-block;width:16px'>{mark}</span>{esc(label)}{extra}</div>")
    return "<div class='steps'>" + "".join(rows) + "</div>"


def _short(why: str | None) -> str:
    if not why:
        return ""
    return "not yet: " + (why.split(": ", 1)[1] if ": " in why else why)


class StatusPanel:
    """State badge, guided steps and connection line."""

    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        self.badge = gui.add_html(self._badge(State.IDLE, "", None))
        self._beat = 0
        self._beat_second = int(time.time())
        self.live = gui.add_html(liveness_html(time.time(), self._beat))
        self.steps = gui.add_html(steps_html(State.IDLE))
        self._last: tuple[object, ...] = ()

    @staticmethod
    def _badge(state: State, reason: str, s: Snapshot | None) -> str:
        colour = STATE_COLOURS.get(state, "#6e7681")
        extra = f"<div style='font-size:11px;color:#c9d1d9;margin-top:2px'>{esc(reason)}</div>" if reason else ""
        conn = ""
        if s is not None and s.connection is not None:
            from .connect import link_name

            conn = (f"<div style='font-size:11px;color:#8b949e;margin-top:2px'>scanner "
                    f"{esc(link_name(s.connection.scanner))} · robot {esc(link_name(s.connection.robot))}</div>")
        return (f"<div id='worker-state' data-state='{state.value}' style='background:{colour};color:white;"
                f"padding:6px 10px;border-radius:6px;font-weight:700;letter-spacing:0.5px'>"
                f"STATE: {esc(state.value.upper().replace('_', ' '))}{extra}</div>{conn}")

    def update(self, s: Snapshot) -> None:
        self.beat()
        key = (s.state, s.state_reason, s.connection.seq if s.connection else None)
        if key == self._last:
            return
        self._last = key
        self.badge.content = self._badge(s.state, s.state_reason, s)
        self.steps.content = steps_html(s.state)

    def beat(self, now_unix_s: float | None = None) -> bool:
        """Send the liveness line anew if a new second began since the last one (True if it was sent)."""
        now = time.time() if now_unix_s is None else now_unix_s
        if int(now) == self._beat_second:
            return False
        self._beat_second = int(now)
        self._beat += 1
        self.live.content = liveness_html(now, self._beat)
        return True
