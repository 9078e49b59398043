"""The Access-i licence block a client registers with (shared/access-i.md, ``authorization/register``).

The block is supplied by the site as a JSON file, either the block itself or ``{"license": {...}}``.
Fields: Name, StartDate, WarnDate, ExpireDate (``YYYYMMDD``), SystemId, the option flags
(IsReadOptionAvailable, IsExecuteOptionAvailable, IsAdvancedOptionAvailable), Version, Hash.
This module checks the shape only; the scanner checks the signature. Never ship a real hash.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REQUIRED_FIELDS = ("Name", "StartDate", "WarnDate", "ExpireDate", "SystemId", "Version", "Hash")
OPTION_FLAGS = ("IsReadOptionAvailable", "IsExecuteOptionAvailable", "IsAdvancedOptionAvailable")
DATE_FIELDS = ("StartDate", "WarnDate", "ExpireDate")


class LicenceError(ValueError):
    """A licence block that is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Licence:
    """A well-formed licence block (the raw dict is sent unchanged)."""

    block: dict[str, Any]
    source: str = "<memory>"

    @property
    def name(self) -> str:
        return str(self.block["Name"])

    def date(self, field: str) -> dt.date:
        return _parse_date(self.block[field], field, self.source)

    def privilege_level(self) -> str:
        """``advanced`` / ``execute`` / ``read`` / ``none`` from the option flags."""
        if self.block.get("IsAdvancedOptionAvailable"):
            return "advanced"
        if self.block.get("IsExecuteOptionAvailable"):
            return "execute"
        if self.block.get("IsReadOptionAvailable"):
            return "read"
        return "none"


def _parse_date(v: Any, field: str, source: str) -> dt.date:
    s = str(v)
    if len(s) != 8 or not s.isdigit():
        raise LicenceError(f"{source}: {field} = {v!r} is not a YYYYMMDD date")
    try:
        return dt.datetime.strptime(s, "%Y%m%d").date()
    except ValueError as exc:
        raise LicenceError(f"{source}: {field} = {v!r} is not a valid date") from exc


def check_licence_block(block: Any, source: str = "<licence>") -> Licence:
    """Validate the shape of a licence block; raise ``LicenceError`` naming what is wrong."""
    if isinstance(block, dict) and "license" in block and isinstance(block["license"], dict):
        block = block["license"]
    if not isinstance(block, dict):
        raise LicenceError(f"{source}: a licence block must be a JSON object, got {type(block).__name__}")
    for f in REQUIRED_FIELDS:
        if f not in block or block[f] in (None, ""):
            raise LicenceError(f"{source}: missing licence field '{f}'")
    for f in OPTION_FLAGS:
        if f in block and not isinstance(block[f], bool):
            raise LicenceError(f"{source}: {f} must be true or false, got {block[f]!r}")
    start, warn, expire = (_parse_date(block[f], f, source) for f in DATE_FIELDS)
    if not start <= warn <= expire:
        raise LicenceError(f"{source}: dates must satisfy StartDate <= WarnDate <= ExpireDate "
                           f"(got {block['StartDate']}, {block['WarnDate']}, {block['ExpireDate']})")
    if not isinstance(block["Hash"], str):
        raise LicenceError(f"{source}: Hash must be a string")
    return Licence(block=dict(block), source=source)


def load_licence(path: str | Path) -> Licence:
    """Read and validate a licence file (the block, or ``{"license": block}``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise LicenceError(f"{p}: cannot read licence file ({exc.strerror})") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LicenceError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    return check_licence_block(data, str(p))


def licence_valid_on(lic: Licence, today: dt.date) -> str | None:
    """None if ``today`` lies within the licence dates, else a refusal reason (the simulator's check)."""
    if today < lic.date("StartDate"):
        return "licenseNotYetValid"
    if today > lic.date("ExpireDate"):
        return "licenseExpired"
    return None


def simulator_licence_path() -> Path:
    """The fake licence shipped for the simulated scanner (static/licence/simulator-licence.json)."""
    return Path(__file__).resolve().parents[2] / "static" / "licence" / "simulator-licence.json"
