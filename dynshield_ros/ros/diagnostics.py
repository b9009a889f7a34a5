"""/diagnostics: status levels and the DiagnosticStatus / DiagnosticArray the nodes publish."""
from __future__ import annotations

from typing import Any, Iterable

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)



def diagnostic(name: str, level: int, message: str, values: dict[str, Any] | None = None,
               hardware_id: str = "dynshield") -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = bytes([level]) if isinstance(level, int) else level
    st.name, st.message, st.hardware_id = name, message, hardware_id
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in (values or {}).items()]
    return st


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def diagnostic_array(stamp: Time, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = list(statuses)
    return arr
