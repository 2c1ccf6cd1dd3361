"""The refiner's settings. Defaults: the values ``benchmarks/bench_safag.py --refine-grid`` chose on
training data (train_seen, train_seen_oblique) and the mount values chosen on dev scans
(``bench_eval.py --mount-grid``); the bundled checkpoint carries its own."""
from __future__ import annotations

from dataclasses import dataclass

from core.config import Fraction, PositiveFloat, PositiveInt, checked_config
from core.errors import ToolkitError
from core.gapart import CLASS_NAMES, REFINE_RULES, get_class

NORMAL_WEIGHTINGS = ("area", "none")


@dataclass(frozen=True)
class RefineConfig:
    """Settings of safag/refine (docs/model.md "Inference: the ensemble and the refiner"); which rules a class uses: core/gapart.py."""
    max_points: PositiveInt = 4096     # points read per part (a seeded draw): 4096 give a plane to ~0.1 deg
    normal_weighting: str = "area"     # plane fit weights: "area" (each pixel's surface area) or "none"
    normal_k: PositiveInt = 16         # neighbours of the local normals the area weights use
    min_incidence_cos: Fraction = 0.2  # incidence cosine clip of the area weights (grazing pixels)
    robust_iters: int = 2              # plane refits without the points > robust_k MADs off the plane
    robust_k: PositiveFloat = 2.5      # that cut, in MADs
    flatness_scale: PositiveFloat = 0.6  # plane: flatness s3/s2 at which the normal gets half the weight
    flatness_power: PositiveFloat = 1.0  # plane: how fast that weight falls with the flatness
    max_angle_deg: float = 45.0        # plane: a normal further than this from every axis is ignored
    face_flatness: float = 0.5         # face: snap instead of blend below this flatness (0: never)
    front_ransac_m: PositiveFloat = 0.004  # front: RANSAC inlier distance (twice the L515's depth noise at 0.5 m)
    front_iterations: PositiveInt = 500    # front: RANSAC iterations
    front_min_inliers: Fraction = 0.3  # front: the plane must hold this share of the points
    front_guard_deg: float = 60.0      # front: and lie further than this from the pose's z (not the tray's floor)
    edge_max_turn_deg: float = 45.0    # outline: the largest turn about the front axis (45: always the nearest edge)
    mount_radius_m: PositiveFloat = 0.08   # mounted: host points this close to the handle's centroid make its front
    mount_min_points: PositiveInt = 20     # mounted: fewer such points, no front
    mount_plane_m: PositiveFloat = 0.004   # mounted: RANSAC inlier distance of that front
    mount_min_inlier_share: Fraction = 0.5  # mounted: the front holds this share of those points
    mount_min_standoff_m: float = 0.005    # mounted: the handle stands at least this far in front of it ...
    mount_max_standoff_m: PositiveFloat = 0.05  # ... and at most this (fixed handles stand 1-4 cm off)
    mount_max_off_centre_m: PositiveFloat = 0.035  # mounted: the front's points centred on the handle within this
    mount_min_facing_cos: Fraction = 0.1   # mounted: the front faces the camera at least this much
    side_grow_m: float = 0.02          # handle_side: a handle may lie this far outside the door's points (x, y)
    side_max_out_m: PositiveFloat = 0.12   # handle_side: ... and this far off the door's plane
    side_min_offset_m: float = 0.02    # handle_side: a handle closer than this to the hinge axis does not vote
    rules: tuple = ()                  # "class:rule+rule" overrides of the class table ("hinge_knob:" for none)

    def __post_init__(self):
        if self.normal_weighting not in NORMAL_WEIGHTINGS:
            raise ToolkitError(f"normal_weighting must be one of {NORMAL_WEIGHTINGS}, got {self.normal_weighting!r}")
        self.rule_table()  # an unknown class or rule raises here

    def rule_table(self) -> dict:
        """{class name: frozenset of rules}: the class table's, with ``rules`` overriding."""
        table = {c: frozenset(get_class(c).refine) for c in CLASS_NAMES}
        for entry in self.rules:
            name, sep, rest = str(entry).partition(":")
            if not sep:
                raise ToolkitError(f"rules entry {entry!r}: expected \"class:rule+rule\"")
            chosen = frozenset(r for r in rest.split("+") if r)
            unknown = sorted(chosen - set(REFINE_RULES))
            if unknown:
                raise ToolkitError(f"rules entry {entry!r}: unknown rule {unknown[0]!r}; rules: {', '.join(REFINE_RULES)}")
            table[get_class(name).name] = chosen
        return table


def rules_override(table: dict) -> tuple:
    """The ``rules`` entries that give ``table`` ({class: rules}) from the class table's."""
    return tuple(f"{c}:{'+'.join(sorted(r))}" for c, r in table.items() if frozenset(r) != frozenset(get_class(c).refine))


# the post-step settings checkpoints stored before the refiner (their "post" config), by what they became
_LEGACY_SWITCHES = ("normal_blend", "normal_classes", "face_classes", "hinge_side", "hinge_class", "front_snap",
                    "front_class", "edge_classes")


def from_legacy(post: dict, source: str = "post-step settings") -> tuple:
    """(ensemble size, RefineConfig) from a checkpoint's pre-refiner "post" config: the same numbers,
    and the class lists and switches as rules (the scene rules, then set in eval, keep the table's)."""
    post = dict(post)
    subsets = post.pop("subsets", 4)
    switch = {k: post.pop(k) for k in _LEGACY_SWITCHES if k in post}
    default = {c: frozenset(get_class(c).refine) for c in CLASS_NAMES}
    table = {}
    for c in CLASS_NAMES:
        own = set()
        if switch.get("normal_blend", True) and c in switch.get("normal_classes", [x for x in CLASS_NAMES if "plane" in default[x]]):
            own.add("plane")
            if c in switch.get("face_classes", [x for x in CLASS_NAMES if "face" in default[x]]):
                own.add("face")
        if switch.get("front_snap", True) and c == switch.get("front_class", "slider_drawer"):
            own.add("front")
        if c in switch.get("edge_classes", [x for x in CLASS_NAMES if "outline" in default[x]]):
            own.add("outline")
        if switch.get("hinge_side", True) and c == switch.get("hinge_class", "hinge_door"):
            own.add("hinge")
        table[c] = own | (default[c] & {"mounted", "handle_front", "handle_side"})
    return subsets, checked_config(RefineConfig, {**post, "rules": list(rules_override(table))}, source)
