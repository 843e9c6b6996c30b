"""Realizer feedback events as BML 1.0 feedback, XML and JSON.

The realizer's events (``posecast.engine.gesture.feedback``) are the feedback events of
``bmlfeedback`` (the same classes under their BML names); this module keeps the names the
service and the offline tools use, and adds the wall time the service stamps on progress.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from posecast.engine.gesture.feedback import BlockEvent, PredictionEvent, SyncEvent, WarningEvent

from .bmlfeedback import Feedback, feedback_to_json, feedback_to_xml

__all__ = ["event_to_json", "event_to_xml", "to_feedback", "with_wall_time"]


def to_feedback(event: Any) -> Feedback:
    """``event`` as a feedback event. Raises TypeError when it is not a realizer event."""
    if isinstance(event, BlockEvent | SyncEvent | WarningEvent | PredictionEvent):
        return event
    raise TypeError(f"not a realizer feedback event: {type(event).__name__}")


def event_to_json(event: Any) -> dict[str, Any]:
    """JSON object of a realizer event (``bmlfeedback.feedback_to_json``)."""
    return feedback_to_json(to_feedback(event))


def event_to_xml(event: Any) -> str:
    """BML 1.0 XML of a realizer event (``bmlfeedback.feedback_to_xml``)."""
    return feedback_to_xml(to_feedback(event))


def with_wall_time(event: Any, wall_time: float) -> Any:
    """A copy of a progress event with ``wall_time`` (POSIX seconds) set; others unchanged."""
    if isinstance(event, BlockEvent | SyncEvent):
        return dataclasses.replace(event, wall_time=float(wall_time))
    return event
