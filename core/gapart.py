"""The GAPart class table (GAPartNet ids and names) with each class's symmetry (CONVENTIONS.md).

Canonical part frame: origin at the box centre, axes along the box edges, ``size_m`` its extents.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ToolkitError

NONE, AXIS, MIRROR = "none", "axis", "mirror"
_RX_PI = np.diag([1.0, -1.0, -1.0])
_RY_PI = np.diag([-1.0, 1.0, -1.0])
_RZ_PI = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class GAPartClass:
    id: int
    name: str
    symmetry_type: str  # "none" | "axis" | "mirror" (what the SAFAG losses are told)
    discrete_syms: tuple  # 3x3 rotations S with R ~ R @ S (identity included)
    continuous_axis: int | None  # canonical axis index (2 = z) of a continuous symmetry, else None
    axis_flip: bool  # continuous symmetry plus 180-degree flips about in-plane axes
    axes_rule: str  # how the canonical axes are defined

    @property
    def symmetry_axis(self) -> np.ndarray | None:
        if self.continuous_axis is None:
            return None
        e = np.zeros(3)
        e[self.continuous_axis] = 1.0
        return e


_I = np.eye(3)
CLASSES: tuple[GAPartClass, ...] = (
    GAPartClass(1, "line_fixed_handle", MIRROR, (_I, _RZ_PI), None, False,
                "x along the bar, z outward from the mounting surface"),
    GAPartClass(2, "round_fixed_handle", AXIS, (_I,), 2, False, "z outward (axis of the pull)"),
    GAPartClass(3, "slider_button", AXIS, (_I,), 2, False, "z outward (pressed along -z)"),
    GAPartClass(4, "hinge_door", MIRROR, (_I, _RY_PI), None, False,
                "x along the hinge axis, hinge edge at y = -sy/2, z outward normal of the front"),
    GAPartClass(5, "slider_drawer", NONE, (_I,), None, False, "x along the pull direction (out), z up, y across"),
    GAPartClass(6, "slider_lid", AXIS, (_I,), 2, False, "z along the lid's axis, pointing out"),
    GAPartClass(7, "hinge_lid", MIRROR, (_I, _RY_PI), None, False, "x along the hinge, z outward normal"),
    GAPartClass(8, "hinge_knob", AXIS, (_I,), 2, True, "z along the rotation axis, pointing out"),
    GAPartClass(9, "hinge_handle", MIRROR, (_I, _RZ_PI), None, False, "x along the bar, z outward"),
)
BY_NAME = {c.name: c for c in CLASSES}
BY_ID = {c.id: c for c in CLASSES}
CLASS_NAMES = tuple(c.name for c in CLASSES)


def get_class(name_or_id) -> GAPartClass:
    """Look a class up by name or id; an unknown one is a ``ToolkitError`` listing the valid names."""
    if isinstance(name_or_id, (int, np.integer)) and int(name_or_id) in BY_ID:
        return BY_ID[int(name_or_id)]
    if isinstance(name_or_id, str) and name_or_id in BY_NAME:
        return BY_NAME[name_or_id]
    raise ToolkitError(f"unknown GAPart class {name_or_id!r}; valid classes: {', '.join(CLASS_NAMES)}")


MIRROR_PROTOCOL_SYMS = (_I, _RX_PI, _RY_PI, _RZ_PI)  # the SAFAG code's mirror protocol set
