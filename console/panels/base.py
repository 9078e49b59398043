"""What every panel gets from the app: the server, a way to submit requests (with the control check), and
notifications. Panels build their widgets in ``__init__`` (inside whatever GUI container is open) and
refresh them in ``update(snapshot)``, which the app's UI thread calls at ≤ 5 Hz. A panel never calls the
scanner or the robot: every action is a worker request.
"""

from __future__ import annotations

import html
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from console.worker import State, refusal_reason
from console.worker.requests import Request

#: A callback from a viser widget (any ``GuiEvent``-like object with ``.client``).
Handler = Callable[[Any], None]


@dataclass
class PanelContext:
    server: viser.ViserServer
    submit: Callable[[Request, viser.ClientHandle | None], bool]
    """Send a request to the worker on behalf of a browser; False (and a polite notice) for a viewer."""
    may_control: Callable[[viser.ClientHandle | None], bool]
    """True if this browser holds control (``None`` = the server itself)."""
    notify: Callable[[viser.ClientHandle | None, str, str, str], None]
    """``notify(client, title, body, colour)``; ``client=None`` notifies every browser."""
    emergency: Callable[[viser.ClientHandle | None], None]
    """EMERGENCY from a browser (admitted for every browser, controlling or not)."""


def set_value(handle: Any, value: Any) -> None:
    """Assign a widget's value from Python (viser then runs its callbacks with ``client=None``)."""
    setattr(handle, "value", value)  # noqa: B010 (viser's property setter is not typed as writable)


def on_request(button: viser.GuiButtonHandle, ctx: PanelContext, make: Callable[[], Request]) -> None:
    """Clicking ``button`` submits ``make()`` for the clicking browser.

    The callback is ``async`` so that viser runs it on its event loop at once instead of queueing it in
    its thread pool: submitting is a non-blocking queue put, and the browser sees the reaction sooner.
    """

    async def cb(event: Any) -> None:
        ctx.submit(make(), event.client)

    button.on_click(cb)


def esc(s: object) -> str:
    return html.escape(str(s))


def gate(button: viser.GuiButtonHandle, kind: str, state: State, done_hint: str = "") -> str | None:
    """Enable ``button`` when the worker admits ``kind`` in ``state``; its hint says why not otherwise.

    The worker enforces the same table (the browser's ``disabled`` is advisory only). Returns the reason.
    """
    why = refusal_reason(kind, state)
    disabled = why is not None
    if button.disabled != disabled:
        button.disabled = disabled
    hint = why or done_hint or None
    if button.hint != hint:
        button.hint = hint
    return why


def set_if_changed(handle: Any, attr: str, value: Any) -> None:
    """Assign only when different (avoids re-sending identical props and re-firing callbacks)."""
    if getattr(handle, attr) != value:
        setattr(handle, attr, value)


def card(title: str, rows: list[tuple[str, str]], *, accent: str = "#4dabf7") -> str:
    """A small dark key/value card as HTML (values are escaped by the caller via :func:`esc`)."""
    body = "".join(f"<tr><td style='color:#8b949e;padding:1px 8px 1px 0;white-space:nowrap'>{esc(k)}</td>"
                   f"<td style='color:#e6edf3;font-variant-numeric:tabular-nums'>{v}</td></tr>" for k, v in rows)
    return (f"<div style='border-left:3px solid {accent};padding:4px 8px;margin:2px 0;background:#161b22;"
            f"border-radius:4px;font-size:12px'><div style='font-weight:600;color:#e6edf3;margin-bottom:2px'>"
            f"{esc(title)}</div><table style='border-collapse:collapse'>{body}</table></div>")
