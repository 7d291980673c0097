"""The MJCF elements every robot model repeats: joints, position servos named after their joints, contact exclusions.

Attribute values are written as Python formats them, so a number reaches MuJoCo exactly as given.
"""

from __future__ import annotations

from collections.abc import Iterable


def _attributes(values: dict[str, object]) -> str:
    return "".join(f' {key}="{value}"' for key, value in values.items() if value is not None)


def _pair(values: tuple[float, float] | None) -> str | None:
    return None if values is None else f"{values[0]} {values[1]}"


def joint(
    name: str,
    axis: str,
    limits: tuple[float, float] | None = None,
    armature: float | None = None,
    damping: float | None = None,
    kind: str | None = None,
) -> str:
    """A ``<joint>``: hinge unless ``kind`` says otherwise, ``limits`` its range (radians or metres)."""
    values = {"name": name, "type": kind, "axis": axis, "range": _pair(limits), "armature": armature}
    return f"<joint{_attributes(values | {'damping': damping})}/>"


def position_servo(
    joint_name: str,
    kp: float,
    ctrlrange: tuple[float, float],
    forcerange: tuple[float, float] | None = None,
) -> str:
    """A critically damped position servo on ``joint_name``, named after it (the controller finds it by that name);
    ``forcerange`` bounds the force a set-point it cannot reach squeezes with (newtons)."""
    values = {"name": joint_name, "joint": joint_name, "kp": kp, "dampratio": 1}
    return f"<position{_attributes(values | {'forcerange': _pair(forcerange), 'ctrlrange': _pair(ctrlrange)})}/>"


def excludes(pairs: Iterable[tuple[str, str]]) -> str:
    """``<exclude>`` elements (inside ``<contact>``): the bodies of each pair do not collide."""
    return "".join(f'<exclude body1="{a}" body2="{b}"/>' for a, b in pairs)


def contact(pairs: Iterable[tuple[str, str]]) -> str:
    """A ``<contact>`` section excluding the body pairs ``pairs`` (empty when there are none)."""
    inner = excludes(pairs)
    return f"<contact>{inner}</contact>" if inner else ""
