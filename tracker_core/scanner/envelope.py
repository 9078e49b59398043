"""The Access-i reply envelope, vectors and time stamps (shared/access-i.md, "Envelope").

Every reply is ``{"result": {"success", "reason", "time"}, "value": ...}`` (setters add ``valueSet`` or
``normalSet`` / ``phaseSet`` / ``readSet``; ``register`` adds ``sessionId`` and ``privilegeLevel``).
Vectors are ``{sag, cor, tra}`` in the patient frame (PCS = LPS mm) and ``{x, y, z}`` in the device frame.
Parsing is tolerant of the variations seen in public client code: key case, ``_`` instead of ``T`` in
the time stamp, a list of three numbers instead of a dict.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .errors import ScannerProtocolError, ScannerRefused

PCS_KEYS = ("sag", "cor", "tra")
DCS_KEYS = ("x", "y", "z")


def access_i_time(t: dt.datetime | None = None) -> str:
    """``YYYYMMDDTHHMMSS.mmm`` (the envelope's ``time``), UTC by default."""
    t = t or dt.datetime.now(dt.UTC)
    return t.strftime("%Y%m%dT%H%M%S.") + f"{t.microsecond // 1000:03d}"


def envelope(value: Any = None, *, success: bool = True, reason: str = "ok", **extra: Any) -> dict[str, Any]:
    """A reply: the result block, ``value`` (omitted when None) and any extra top-level fields."""
    out: dict[str, Any] = {"result": {"success": success, "reason": reason, "time": access_i_time()}}
    if value is not None:
        out["value"] = value
    out.update(extra)
    return out


@dataclass(frozen=True)
class Reply:
    """A parsed successful reply: the whole JSON object plus its ``value`` (None when absent)."""

    body: dict[str, Any]
    reason: str
    time: str

    @property
    def value(self) -> Any:
        return self.body.get("value")

    def get(self, key: str, default: Any = None) -> Any:
        return self.body.get(key, default)


def parse_reply(body: Any, call: str) -> Reply:
    """Check the envelope of a reply to ``call``; raise ``ScannerRefused`` on ``success: false``."""
    if not isinstance(body, dict):
        raise ScannerProtocolError(f"{call}: reply is {type(body).__name__}, expected a JSON object")
    result = _get_ci(body, "result")
    if not isinstance(result, dict):
        raise ScannerProtocolError(f"{call}: reply has no 'result' object (keys: {sorted(body)})")
    success = _get_ci(result, "success")
    if not isinstance(success, bool):
        raise ScannerProtocolError(f"{call}: result.success is {success!r}, expected true or false")
    reason = _get_ci(result, "reason")
    reason_s = "" if reason is None else str(reason)
    if not success:
        raise ScannerRefused(reason_s or "unspecified", call)
    return Reply(body=body, reason=reason_s, time=str(_get_ci(result, "time") or ""))


def _get_ci(d: Mapping[str, Any], key: str) -> Any:
    if key in d:
        return d[key]
    low = key.lower()
    for k, v in d.items():
        if isinstance(k, str) and k.lower() == low:
            return v
    return None


def get_field(d: Mapping[str, Any], key: str, where: str) -> Any:
    """``d[key]`` matched without regard to case; a clear protocol error when missing."""
    v = _get_ci(d, key)
    if v is None:
        raise ScannerProtocolError(f"{where}: missing field '{key}'")
    return v


def vector_from(obj: Any, keys: tuple[str, str, str], where: str) -> FloatArray:
    """A 3-vector from ``{sag, cor, tra}`` / ``{x, y, z}`` (any case) or a list of three numbers."""
    if isinstance(obj, Mapping):
        vals = []
        for k in keys:
            v = _get_ci(obj, k)
            if v is None:
                raise ScannerProtocolError(f"{where}: missing component '{k}' (got keys {sorted(obj)})")
            vals.append(v)
    elif isinstance(obj, (list, tuple)) and len(obj) == 3:
        vals = list(obj)
    else:
        raise ScannerProtocolError(f"{where}: expected an object with keys {keys}, got {obj!r:.80}")
    try:
        a = np.array([float(v) for v in vals], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScannerProtocolError(f"{where}: non-numeric component in {obj!r:.80}") from exc
    if not np.all(np.isfinite(a)):
        raise ScannerProtocolError(f"{where}: non-finite component in {obj!r:.80}")
    return a


def pcs(v: ArrayLike) -> dict[str, float]:
    """Patient LPS vector → ``{sag, cor, tra}``."""
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return {k: float(x) for k, x in zip(PCS_KEYS, a, strict=True)}


def dcs(v: ArrayLike) -> dict[str, float]:
    """Device-frame vector → ``{x, y, z}``."""
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return {k: float(x) for k, x in zip(DCS_KEYS, a, strict=True)}


def from_pcs(obj: Any, where: str) -> FloatArray:
    return vector_from(obj, PCS_KEYS, where)


def from_dcs(obj: Any, where: str) -> FloatArray:
    return vector_from(obj, DCS_KEYS, where)


def parse_acquisition_time(date: str, time: str, tz: dt.tzinfo = dt.UTC) -> dt.datetime:
    """``YYYYMMDD`` + ``HHMMSS[.ffffff]`` (the frame's scanner clock) as an aware datetime in ``tz``."""
    d = str(date).strip()
    t = str(time).strip()
    try:
        base = dt.datetime.strptime(d + t[:6], "%Y%m%d%H%M%S")
    except ValueError as exc:
        raise ScannerProtocolError(f"acquisition date/time {d!r} {t!r} is not YYYYMMDD HHMMSS.ffffff") from exc
    frac = t[6:]
    micro = 0
    if frac:
        if not frac.startswith(".") or not frac[1:].isdigit():
            raise ScannerProtocolError(f"acquisition time {t!r}: bad fractional seconds")
        micro = round(float("0" + frac) * 1e6)
    return base.replace(tzinfo=tz) + dt.timedelta(microseconds=micro)


def format_acquisition_time(t: dt.datetime) -> tuple[str, str]:
    """An aware or naive datetime → (``YYYYMMDD``, ``HHMMSS.ffffff``)."""
    return t.strftime("%Y%m%d"), t.strftime("%H%M%S.") + f"{t.microsecond:06d}"


def finite_float(v: Any, where: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as exc:
        raise ScannerProtocolError(f"{where}: {v!r:.40} is not a number") from exc
    if not math.isfinite(f):
        raise ScannerProtocolError(f"{where}: {v!r} is not finite")
    return f
