"""The operator console in the browser (viser). viser is imported only here and in console.panels."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .app import ConsoleApp

__all__ = ["ConsoleApp"]


def __getattr__(name: str) -> Any:
    # Lazy: importing console.ui.model (as the panels do) must not import the app, which imports the panels.
    if name == "ConsoleApp":
        from .app import ConsoleApp

        return ConsoleApp
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
