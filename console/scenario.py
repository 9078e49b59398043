"""Scenario files for the headless procedure and the benchmarks (format: docs/scenarios.md).

A scenario says what the simulated suite looks like (phantom, lesion, robot placement noise, stepper
skipping, scanner timing), what the operator does (target, optional entry, insertion policy) and which faults
happen when. Every field is optional; unknown keys are an error (a typo must not pass silently).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

FaultKind = Literal["scanner_disconnect", "robot_disconnect", "drop_frames", "pressure_drop", "skip"]
FAULT_KINDS: tuple[str, ...] = ("scanner_disconnect", "robot_disconnect", "drop_frames", "pressure_drop", "skip")
WHEN_KEYS = ("after_update", "after_state")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class LesionSpec:
    kind: Literal["box", "sphere"] = "box"
    center_patient_mm: tuple[float, float, float] = (10.0, -15.0, 5.0)
    size_mm: tuple[float, float, float] = (23.0, 14.0, 7.0)
    """Box edge lengths along patient x, y, z (box only)."""
    diameter_mm: float = 5.0
    """Sphere diameter (sphere only)."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    after_update: int | None = None
    """Inject after this many tracking updates (needle estimates)."""
    after_state: str | None = None
    """Inject when the worker enters this state (e.g. ``aligned``)."""
    in_motion: bool = False
    """Once the trigger above is met, wait for the next robot motion and inject as it starts (the command sent)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Kind-specific: ``joint``/``steps`` (skip), ``supply_kPa``/``duration_s``/``joints`` (pressure_drop),
    ``count`` (drop_frames), ``duration_s`` (robot_disconnect)."""


@dataclass(frozen=True)
class Scenario:
    seed: int = 0
    needle_gauge: int = 14
    lesion: LesionSpec = field(default_factory=LesionSpec)
    target_patient_mm: tuple[float, float, float] | None = None
    """Default: the lesion centre."""
    entry_patient_mm: tuple[float, float, float] | None = None
    skip_prob: float = 0.0
    """Per-step loss probability at nominal pressure (all joints)."""
    step_rate_loaded_hz: float | None = None
    step_rate_unloaded_hz: float | None = None
    slice_period_s: float = 0.289
    volume_duration_s: float = 4.0
    renderer: Literal["mrsim", "reslice"] = "mrsim"
    closed_loop: bool = True
    insert_step_mm: float = 5.0
    target_tolerance_mm: float = 2.0
    initial_insert_mm: float = 10.0
    max_time_s: float = 600.0
    faults: tuple[FaultSpec, ...] = ()
    source: str = "<defaults>"

    @property
    def target(self) -> tuple[float, float, float]:
        return self.target_patient_mm if self.target_patient_mm is not None else self.lesion.center_patient_mm


def _vec3(v: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(v, list | tuple) or len(v) != 3 or not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        raise ScenarioError(f"{where}: expected [x, y, z] numbers in mm, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _num(v: Any, where: str, *, positive: bool = False, lo: float | None = None, hi: float | None = None) -> float:
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise ScenarioError(f"{where}: expected a number, got {v!r}")
    x = float(v)
    if positive and not x > 0:
        raise ScenarioError(f"{where}: must be > 0, got {x}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ScenarioError(f"{where}: must be within [{lo}, {hi}], got {x}")
    return x


def _keys(d: dict[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ScenarioError(f"{where}: unknown key(s) {extra}; allowed: {sorted(allowed)}")


def parse_scenario(data: Any, source: str = "<scenario>") -> Scenario:
    """Validate a decoded scenario object."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario must be a JSON object")
    top = {"seed", "needle_gauge", "lesion", "target_patient_mm", "entry_patient_mm", "robot", "scanner",
           "procedure", "faults", "description"}
    _keys(data, top, source)
    kw: dict[str, Any] = {"source": source}
    if "seed" in data:
        if not isinstance(data["seed"], int) or isinstance(data["seed"], bool):
            raise ScenarioError(f"{source}: seed must be an integer, got {data['seed']!r}")
        kw["seed"] = data["seed"]
    if "needle_gauge" in data:
        g = data["needle_gauge"]
        if not isinstance(g, int) or isinstance(g, bool) or not 9 <= g <= 22:
            raise ScenarioError(f"{source}: needle_gauge must be an integer gauge 9..22, got {g!r}")
        kw["needle_gauge"] = g
    if "lesion" in data:
        le = data["lesion"]
        if not isinstance(le, dict):
            raise ScenarioError(f"{source}: lesion must be an object")
        _keys(le, {"kind", "center_patient_mm", "size_mm", "diameter_mm"}, f"{source}: lesion")
        kind = le.get("kind", "box")
        if kind not in ("box", "sphere"):
            raise ScenarioError(f"{source}: lesion.kind must be 'box' or 'sphere', got {kind!r}")
        lk: dict[str, Any] = {"kind": kind}
        if "center_patient_mm" in le:
            lk["center_patient_mm"] = _vec3(le["center_patient_mm"], f"{source}: lesion.center_patient_mm")
        if "size_mm" in le:
            sz = _vec3(le["size_mm"], f"{source}: lesion.size_mm")
            if min(sz) <= 0:
                raise ScenarioError(f"{source}: lesion.size_mm must be positive, got {list(sz)}")
            lk["size_mm"] = sz
        if "diameter_mm" in le:
            lk["diameter_mm"] = _num(le["diameter_mm"], f"{source}: lesion.diameter_mm", positive=True)
        kw["lesion"] = LesionSpec(**lk)
    for key in ("target_patient_mm", "entry_patient_mm"):
        if data.get(key) is not None:
            kw[key] = _vec3(data[key], f"{source}: {key}")
    rb = data.get("robot", {})
    if not isinstance(rb, dict):
        raise ScenarioError(f"{source}: robot must be an object")
    _keys(rb, {"skip_prob", "step_rate_loaded_hz", "step_rate_unloaded_hz"}, f"{source}: robot")
    if "skip_prob" in rb:
        kw["skip_prob"] = _num(rb["skip_prob"], f"{source}: robot.skip_prob", lo=0.0, hi=0.5)
    for key in ("step_rate_loaded_hz", "step_rate_unloaded_hz"):
        if key in rb:
            kw[key] = _num(rb[key], f"{source}: robot.{key}", positive=True)
    sc = data.get("scanner", {})
    if not isinstance(sc, dict):
        raise ScenarioError(f"{source}: scanner must be an object")
    _keys(sc, {"slice_period_s", "volume_duration_s", "renderer"}, f"{source}: scanner")
    for key in ("slice_period_s", "volume_duration_s"):
        if key in sc:
            kw[key] = _num(sc[key], f"{source}: scanner.{key}", positive=True)
    if "renderer" in sc:
        if sc["renderer"] not in ("mrsim", "reslice"):
            raise ScenarioError(f"{source}: scanner.renderer must be 'mrsim' or 'reslice', got {sc['renderer']!r}")
        kw["renderer"] = sc["renderer"]
    pr = data.get("procedure", {})
    if not isinstance(pr, dict):
        raise ScenarioError(f"{source}: procedure must be an object")
    _keys(pr, {"closed_loop", "insert_step_mm", "target_tolerance_mm", "initial_insert_mm", "max_time_s"},
          f"{source}: procedure")
    if "closed_loop" in pr:
        if not isinstance(pr["closed_loop"], bool):
            raise ScenarioError(f"{source}: procedure.closed_loop must be true or false")
        kw["closed_loop"] = pr["closed_loop"]
    for key, lo, hi in (("insert_step_mm", 0.25, 30.0), ("target_tolerance_mm", 0.1, 20.0),
                        ("initial_insert_mm", 1.0, 30.0), ("max_time_s", 1.0, 36000.0)):
        if key in pr:
            kw[key] = _num(pr[key], f"{source}: procedure.{key}", lo=lo, hi=hi)
    faults = data.get("faults", [])
    if not isinstance(faults, list):
        raise ScenarioError(f"{source}: faults must be a list")
    out = []
    for i, f in enumerate(faults):
        where = f"{source}: faults[{i}]"
        if not isinstance(f, dict):
            raise ScenarioError(f"{where}: must be an object")
        kind = f.get("kind")
        if kind not in FAULT_KINDS:
            raise ScenarioError(f"{where}: kind must be one of {list(FAULT_KINDS)}, got {kind!r}")
        when = [k for k in WHEN_KEYS if k in f]
        if len(when) != 1:
            raise ScenarioError(f"{where}: give exactly one of {list(WHEN_KEYS)}")
        after_update = None
        after_state = None
        if "after_update" in f:
            au = f["after_update"]
            if not isinstance(au, int) or isinstance(au, bool) or au < 0:
                raise ScenarioError(f"{where}: after_update must be a non-negative integer, got {au!r}")
            after_update = au
        else:
            after_state = str(f["after_state"])
        in_motion = f.get("in_motion", False)
        if not isinstance(in_motion, bool):
            raise ScenarioError(f"{where}: in_motion must be true or false, got {in_motion!r}")
        params = {k: v for k, v in f.items() if k not in ("kind", "in_motion", *WHEN_KEYS)}
        out.append(FaultSpec(kind=kind, after_update=after_update, after_state=after_state, in_motion=in_motion,
                             params=params))
    kw["faults"] = tuple(out)
    return Scenario(**kw)


def load_scenario(path: str | Path | None) -> Scenario:
    """Read a scenario file (None: all defaults)."""
    if path is None:
        return Scenario()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read scenario ({exc.strerror})") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    return parse_scenario(data, str(p))
