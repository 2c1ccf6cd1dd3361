"""Settings of the ground-truth stage: one frozen dataclass per command, documented defaults.

Defaults follow the paper's real-world pipeline where it gives a value (0.01-0.35 m above the table,
FPFH + RANSAC, yaw search, multi-stage point-to-plane ICP) and PLATFORM_NOTES.md otherwise
(FPFH at 2 cm: 10/10 correct on fused scans; 1 cm is ~20x slower).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from core.config import PerStage

# What the in-situ profile changes (a cabinet in place, 0.5-3 m, no table): the support is the floor,
# walls are removed, sizes and tolerances scale with the range. Set by scaling the tabletop values
# with the range and checked on the tests' cabinet against a wall, not tuned (docs/gt.md, In-situ scenes).
OBJECT_IN_SITU = {
    "max_depth_m": 3.0, "accum_voxel_m": 0.008, "plane_voxel_m": 0.02, "plane_dist_m": 0.015,
    "max_height_m": 2.5, "cluster_eps_m": 0.05, "wall_min_extent_m": 1.2, "picks_crop_m": 0.02,
    "fpfh_voxel_m": 0.04, "icp_voxels_m": (0.02, 0.01, 0.005), "icp_max_dist_m": (0.06, 0.024, 0.012),
    "inlier_dist_m": 0.01, "max_rmse_m": 0.006, "max_table_gap_m": 0.012,
}
LABELS_IN_SITU = {"agree_tol_m": 0.04, "residual_flag_mm": 8.0, "box_margin_m": 0.006}


@dataclass(frozen=True)
class ObjectConfig:
    """`gt object`: localise the object in the fused depth and register the reference mesh."""
    PROFILES: ClassVar[dict] = {"tabletop": {}, "in-situ": OBJECT_IN_SITU}
    PROFILE_FIELD: ClassVar[str] = "scene"
    scene: str = "tabletop"          # settings profile (tabletop, in-situ); `gt object` takes recon's by default
    # accumulation of depth frames in the world
    frame_stride: int = 2            # use every n-th tracked frame (neighbours see the same surface)
    pixel_stride: int = 4            # back-project every n-th row/column
    max_depth_m: float = 2.0         # ignore readings farther than this
    accum_voxel_m: float = 0.004     # voxel of the accumulated scene cloud
    picks_frame_weighted: bool = True  # picks + ICP fits each frame's points (a surface counts once per
                                       # frame that saw it), not the voxel union, so a segment of frames
                                       # the recon placed a few mm off the rest does not decide the pose
    # table plane and object cluster (paper: keep 0.01 to 0.35 m above the table)
    plane_voxel_m: float = 0.01
    plane_dist_m: float = 0.008
    plane_iterations: int = 1000
    plane_max_tilt_deg: float = 35.0  # table normal within this of the cameras' mean "up" (-y)
    plane_min_fraction: float = 0.2  # candidate planes need this fraction of the largest one's inliers
    min_height_m: float = 0.01
    max_height_m: float = 0.35
    cluster_eps_m: float = 0.025
    cluster_min_points: int = 10
    wall_min_extent_m: float | None = None  # in-situ: upright planes this wide are walls, removed (None: none)
    picks_crop_m: float | None = None  # with picks: the object is the points within this of the reference
                                       # posed by the picks, no support plane needed (None: the table band)
    # automatic registration
    reference_points: int = 40000     # points sampled on the reference mesh
    fpfh_voxel_m: float = 0.02
    ransac_max_iterations: int = 100000
    ransac_confidence: float = 0.999
    seed: int = 0
    yaw_step_deg: float = 10.0       # discrete yaw search about the table normal
    # multi-stage point-to-plane ICP: (voxel, max correspondence distance, iterations) per stage
    icp_voxels_m: PerStage = (0.01, 0.005, 0.0025)
    icp_max_dist_m: PerStage = (0.03, 0.012, 0.006)
    icp_iterations: PerStage = (30, 30, 40)
    # quality: fitness = fraction of object points within inlier_dist_m of the posed reference
    inlier_dist_m: float = 0.005
    min_fitness: float = 0.80        # below: suspect
    max_rmse_m: float = 0.003        # above: suspect
    ambiguity_margin: float = 0.02   # a different yaw within this fitness of the best: suspect
    ambiguity_min_deg: float = 20.0  # hypotheses this far apart in yaw count as different
    # plausibility (bench_gt's 9 good automatic poses: within 1 mm of the table, <= 10 % back faces;
    # the laptop that slid onto its base's underside: 18 mm above, 38 %)
    max_table_gap_m: float = 0.005   # posed reference's lowest point this far off the table: suspect
    max_back_face_fraction: float = 0.25  # matched points on faces no camera faces: suspect above
    reseat_on_table: bool = True     # a winner off the table: drop it onto the table, refine, keep if it fits
    # picks
    pick_min_spread_m: float = 0.01  # picks must span at least this off their best-fit line
    pick_max_residual_m: float = 0.02  # SVD residual above this: the picks disagree (suspect)


@dataclass(frozen=True)
class PartConfig:
    """`gt part`: define a part's canonical box in the object frame."""
    reference_points: int = 20000
    icp_voxels_m: PerStage = (0.004, 0.002, 0.001)
    icp_max_dist_m: PerStage = (0.012, 0.005, 0.0025)
    icp_iterations: PerStage = (30, 30, 40)
    pick_min_spread_m: float = 0.002  # part picks: spread off their best-fit line (small buttons)
    inlier_dist_m: float = 0.002
    min_fitness: float = 0.95        # a part mesh of the same object fits ~1.0; a slid/rotated one less
    # extraction defaults (an extract JSON may override each)
    extract_margin_m: float = 0.005
    extract_depth_band_m: float = 0.01
    extract_normal_tol_deg: float = 30.0
    extract_plane_sd_m: float = 0.001  # depth sd of an extracted surface (its mesh's own noise): docs/uncertainty.md


@dataclass(frozen=True)
class LabelConfig:
    """`gt labels`: per-frame pose, visible pixels and the depth-residual check."""
    PROFILES: ClassVar[dict] = {"tabletop": {}, "in-situ": LABELS_IN_SITU}
    PROFILE_FIELD: ClassVar[str] = "scene"
    scene: str = "tabletop"          # settings profile (tabletop, in-situ); `gt labels` takes recon's by default
    agree_tol_m: float = 0.02        # measured depth within this of the rendered part: visible
    residual_flag_mm: float = 4.0    # median |measured - rendered| above this: flagged frame
    min_visible_px: int = 50         # fewer visible pixels: residual not trusted, not flagged
    box_margin_m: float = 0.003      # box-only parts: triangles with centroid in the box + margin
    mesh_dist_m: float = 0.002       # mesh parts: triangles with centroid within this of the part mesh
    frame_stride: int = 1            # label every n-th frame (1: all; more for a quick check)
    write_masks: bool = True
    write_bop: bool = True
    # label uncertainty (docs/uncertainty.md): each link's raw covariance times its factor squared
    uncertainty_scales: tuple = (5.51, 0.115, 1.0)  # sd factors of T_wc, T_wo, T_op (fitted: bench_uncertainty.py)
    uncertainty_floor: tuple = (0.0806, 0.437)  # (deg, mm): sd of an isotropic floor in the camera frame (fitted)
    uncertainty_inflation: tuple = (0.417, 0.460)  # (rotation, translation) sd factors that make 95 % hold (fitted)
    uncertainty_depth_scale: float = 0.871  # sd factor of the error the frame's own depth measures (fitted; 0: not used)
    depth_fit_min_px: int = 500      # fewer object pixels agreeing with the measured depth: no depth term
    refine_to_depth: bool = False    # move each frame's labels by what its depth measures (docs/uncertainty.md)
    refine_max_mm: float = 10.0      # ... unless the object's centre would move more than this
    refine_max_deg: float = 2.0      # ... or it would turn more than this (then flagged, not moved)
    refine_iterations: int = 4       # depth fits at most, each from a new rendering
    uncertainty_flag_deg: float = 2.5  # rotation 95 % bound above this: flagged (half of 5deg2cm's 5 deg)
    uncertainty_flag_mm: float = 10.0  # translation 95 % bound above this: flagged (half of 5deg2cm's 2 cm)
