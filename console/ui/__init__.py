"""The operator console in the browser (viser). viser is imported only here and in console.panels."""

from .app import ConsoleApp

__all__ = ["ConsoleApp"]
