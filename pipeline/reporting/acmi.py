"""Tacview's ACMI 2.2 text format: a flight recording that Tacview (and other viewers) replay.

A `Recording` holds the header (reference time, longitude and latitude), the objects' fixed
properties, and frames: at `#<seconds>`, per object its position and attitude
`T=Lon|Lat|Alt|Roll|Pitch|Yaw` (longitude and latitude as offsets from the reference, degrees;
altitude in metres above sea level; attitude in degrees) and any other properties, then the
frame's events (`0,Event=Message|<id>|text`, `0,Event=Bookmark|text`). Text values have their
commas escaped (`\\,`) and line breaks continued with a trailing backslash, as the format asks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.infra.artifacts import atomic_path

__all__ = ["Event", "Recording", "escape"]

_HEADER = ("FileType=text/acmi/tacview", "FileVersion=2.2")
EVENT_KINDS = ("Message", "Bookmark")


def escape(text: str) -> str:
    """A text value as ACMI writes it: commas escaped, line breaks continued."""
    return str(text).replace(",", "\\,").replace("\n", "\\\n")


def _value(value: object) -> str:
    if isinstance(value, bool | np.bool_):
        return "1" if value else "0"
    if isinstance(value, float | np.floating):
        return f"{float(value):.6g}"
    return escape(str(value))


@dataclass(frozen=True)
class Event:
    """One event of a frame."""

    kind: str
    """Message or Bookmark."""
    text: str
    obj: str | None = None
    """The hex id of the object it is about (Message only)."""

    def line(self) -> str:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {self.kind!r}")
        about = f"{self.obj}|" if self.obj is not None else ""
        return f"0,Event={self.kind}|{about}{escape(self.text)}"


@dataclass
class Recording:
    """An ACMI recording built frame by frame; `write` puts it on disk atomically."""

    reference_time: str
    """ISO 8601 UTC time of t = 0, e.g. 2026-01-01T12:00:00Z."""
    reference_lon: float
    reference_lat: float
    title: str = ""
    objects: dict[str, dict[str, object]] = field(default_factory=dict)
    """Hex id -> the properties written with its first appearance (Name, Type, ...)."""
    _lines: list[str] = field(default_factory=list)
    _last_t: float = -np.inf
    _seen: set[str] = field(default_factory=set)

    def add_object(self, obj: str, **properties: object) -> None:
        """Declare an object by its hex id; its properties go with its first frame."""
        int(obj, 16)  # ACMI ids are hexadecimal
        self.objects[obj] = properties

    def frame(
        self,
        t_s: float,
        poses: Mapping[str, np.ndarray],
        properties: Mapping[str, Mapping[str, object]] | None = None,
        events: Sequence[Event] = (),
    ) -> None:
        """One instant: per object id its (lon, lat, alt_m, roll, pitch, yaw) and properties."""
        if not t_s > self._last_t:
            raise ValueError(f"frame times must increase: {t_s} after {self._last_t}")
        self._last_t = t_s
        self._lines.append(f"#{t_s:.2f}")
        properties = properties or {}
        for obj, pose in poses.items():
            if obj not in self.objects:
                raise KeyError(f"object {obj} was not declared with add_object")
            lon, lat, alt, roll, pitch, yaw = (float(v) for v in pose)
            fields = [
                f"T={lon - self.reference_lon:.7f}|{lat - self.reference_lat:.7f}|"
                f"{alt:.2f}|{roll:.2f}|{pitch:.2f}|{yaw:.2f}"
            ]
            extra = dict(properties.get(obj, {}))
            if obj not in self._seen:
                extra = {**self.objects[obj], **extra}
                self._seen.add(obj)
            fields += [f"{k}={_value(v)}" for k, v in extra.items()]
            self._lines.append(f"{obj}," + ",".join(fields))
        self._lines += [e.line() for e in events]

    def text(self) -> str:
        head = [
            *_HEADER,
            f"0,ReferenceTime={self.reference_time}",
            f"0,ReferenceLongitude={self.reference_lon:.7f}",
            f"0,ReferenceLatitude={self.reference_lat:.7f}",
        ]
        if self.title:
            head.append(f"0,Title={escape(self.title)}")
        return "\n".join(head + self._lines) + "\n"

    def write(self, path: Path | str) -> Path:
        with atomic_path(path) as tmp:
            tmp.write_text(self.text(), encoding="utf-8")
        return Path(path)
