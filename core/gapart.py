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
    front_axis: int  # canonical axis along the outward normal of the part's visible front (2 = z; a drawer's pull axis x)
    refine: tuple  # the pose refiner's measurements for this class (safag/refine, REFINE_RULES; chosen on training data)
    mounted_on: tuple = ()  # the classes this part stands on (a fixed handle on a drawer's or a door's front)
    long_axis: int | None = None  # canonical axis along a bar (a bar handle's x), else None

    @property
    def symmetry_axis(self) -> np.ndarray | None:
        if self.continuous_axis is None:
            return None
        e = np.zeros(3)
        e[self.continuous_axis] = 1.0
        return e


# What the pose refiner (safag/refine) may measure on a part and use (docs/model.md "Refiner"):
REFINE_RULES = {
    "plane": "the least-squares plane of the part's points blends into the axis nearest its normal",
    "face": "with plane: a flat part's front axis snaps onto that normal (signed by the camera or the symmetry)",
    "front": "the largest RANSAC plane sets the front axis (a drawer's front, not its tray)",
    "outline": "the smallest rectangle around the front's points sets the in-plane axes",
    "hinge": "a probe on the point density near each edge votes the hinge side",
    "mounted": "a handle's front axis (and a bar's long axis) from the host front it stands on",
    "handle_front": "a drawer's front axis and outline from the front its handle stands on",
    "handle_side": "a door's hinge side from the handle seen on it (the handle is at the free edge)",
}
_I = np.eye(3)
CLASSES: tuple[GAPartClass, ...] = (
    GAPartClass(1, "line_fixed_handle", MIRROR, (_I, _RZ_PI), None, False,
                "x along the bar, z outward from the mounting surface", 2, ("plane", "outline", "mounted"),
                ("slider_drawer", "hinge_door"), 0),
    GAPartClass(2, "round_fixed_handle", AXIS, (_I,), 2, False, "z outward (axis of the pull)", 2, ("plane", "mounted"),
                ("slider_drawer", "hinge_door")),
    GAPartClass(3, "slider_button", AXIS, (_I,), 2, False, "z outward (pressed along -z)", 2, ("plane", "face")),
    GAPartClass(4, "hinge_door", MIRROR, (_I, _RY_PI), None, False,
                "x along the hinge axis, hinge edge at y = -sy/2, z outward normal of the front", 2,
                ("plane", "face", "outline", "hinge", "handle_side")),
    GAPartClass(5, "slider_drawer", NONE, (_I,), None, False, "x along the pull direction (out), z up, y across", 0,
                ("front", "outline", "handle_front")),
    GAPartClass(6, "slider_lid", AXIS, (_I,), 2, False, "z along the lid's axis, pointing out", 2, ("plane", "face", "outline")),
    GAPartClass(7, "hinge_lid", MIRROR, (_I, _RY_PI), None, False, "x along the hinge, z outward normal", 2,
                ("plane", "outline")),
    GAPartClass(8, "hinge_knob", AXIS, (_I,), 2, True, "z along the rotation axis, pointing out", 2, ()),
    GAPartClass(9, "hinge_handle", MIRROR, (_I, _RZ_PI), None, False, "x along the bar, z outward", 2, ("plane", "outline"), (), 0),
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
