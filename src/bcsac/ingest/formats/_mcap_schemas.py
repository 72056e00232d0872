"""JSON Schemas (draft 2020-12) of the bcsac MCAP channels, written into every file we produce."""

from __future__ import annotations

from typing import Any

from bcsac.schema import AgentType, LightState, MapFeatureType, enum_names

LOG_INFO_TOPIC = "/bcsac/log_info"
EGO_TOPIC = "/bcsac/ego_state"
OBJECTS_TOPIC = "/bcsac/tracked_objects"
MAP_TOPIC = "/bcsac/map"
LIGHTS_TOPIC = "/bcsac/traffic_lights"
BCSAC_TOPICS = (LOG_INFO_TOPIC, EGO_TOPIC, OBJECTS_TOPIC, MAP_TOPIC, LIGHTS_TOPIC)

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NUMBER: dict[str, Any] = {"type": ["number", "null"], "description": "null encodes NaN"}
_INT: dict[str, Any] = {"type": "integer"}
_TIME: dict[str, Any] = {"type": "integer", "description": "ns since the Unix epoch"}


def _names(kind: Any) -> list[str]:
    return [n for n in enum_names(kind) if n]


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _object(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": _DRAFT,
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


_FEATURE = {
    "type": "object",
    "properties": {
        "id": _INT,
        "type": {"enum": _names(MapFeatureType)},
        "x": _array(_NUMBER),
        "y": _array(_NUMBER),
        "successors": _array(_INT),
    },
    "required": ["id", "type", "x", "y", "successors"],
}

SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    LOG_INFO_TOPIC: (
        "bcsac.LogInfo",
        _object(
            "bcsac.LogInfo",
            {
                "log_id": {"type": "string"},
                "vehicle_id": {"type": "string"},
                "day": {"type": "string", "pattern": r"^\d{4}-\d{2}-\d{2}$"},
            },
        ),
    ),
    EGO_TOPIC: (
        "bcsac.EgoState",
        _object(
            "bcsac.EgoState",
            {
                "timestamp_ns": _TIME,
                "x": _NUMBER,
                "y": _NUMBER,
                "heading": _NUMBER,
                "vx": _NUMBER,
                "vy": _NUMBER,
                "length": _NUMBER,
                "width": _NUMBER,
            },
        ),
    ),
    OBJECTS_TOPIC: (
        "bcsac.TrackedObjects",
        _object(
            "bcsac.TrackedObjects",
            {
                "timestamp_ns": _TIME,
                "track_id": _array({"type": "string"}),
                "type": _array({"enum": _names(AgentType)}),
                "x": _array(_NUMBER),
                "y": _array(_NUMBER),
                "heading": _array(_NUMBER),
                "vx": _array(_NUMBER),
                "vy": _array(_NUMBER),
                "length": _array(_NUMBER),
                "width": _array(_NUMBER),
            },
        ),
    ),
    MAP_TOPIC: ("bcsac.Map", _object("bcsac.Map", {"features": _array(_FEATURE)})),
    LIGHTS_TOPIC: (
        "bcsac.TrafficLights",
        _object(
            "bcsac.TrafficLights",
            {
                "timestamp_ns": _TIME,
                "light_id": _array(_INT),
                "x": _array(_NUMBER),
                "y": _array(_NUMBER),
                "lane_id": _array(_INT),
                "state": _array({"enum": _names(LightState)}),
            },
        ),
    ),
}
"""topic -> (schema name, JSON Schema)."""
