"""Settings of the reconstruction stage (paper defaults where the paper gives one)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from core.config import Fraction, Interval, PerStage, PositiveFloat, PositiveInt

# The defaults each scene profile changes (ReconConfig.scene); every other field keeps its default,
# and a config file's own values override these. How each was chosen: docs/recon.md, Scene profiles.
SCENE_PROFILES: dict[str, dict] = {
    "tabletop": {},  # the paper's capture: an object on a table, 0.15-1.2 m
    "in-situ": {  # a cabinet, a fridge or an oven in place: no table, walls and floor, 0.5-3 m
        "depth_max_m": 3.0, "crop_x_m": (-2.5, 2.5), "crop_y_m": (-2.5, 2.5),
        "plane_removal": False,  # the floor and the walls are what holds the camera; there is no table
        "refine_table": False,
        "track_voxel_m": 0.035, "normal_radius_m": 0.10,  # 12 / 45 mm: ATE 11-22 mm, orbit 0.7-1.5 % too large
        "icp_max_dist_m": (0.09, 0.045), "tukey_k_m": 0.06, "tukey_k_fine_m": 0.015,
        "max_inlier_rmse_m": 0.06, "max_step_m": 0.3,
        "keyframe_step_m": 0.3, "loop_max_dist_m": 0.8,
        "loop_min_gap": 3, "loop_min_fitness": 0.3,  # 10 keyframes are ~3 m; a room revisit overlaps 0.35-0.45
        "refine_max_dist_m": 0.03, "refine_model_voxel_m": 0.018, "refine_table_voxel_m": 0.06,
        "pose_check_residual_floor_m": 0.003, "pose_check_prior_floor_m": 0.0015,
        "voxel_size_m": 0.012,
    },
}


@dataclass(frozen=True)
class ReconConfig:
    PROFILES: ClassVar[dict] = SCENE_PROFILES
    PROFILE_FIELD: ClassVar[str] = "scene"

    scene: str = "tabletop"
    """Scene profile whose defaults apply: tabletop (the paper's values) or in-situ (no table, 0.5-3
    m; SCENE_PROFILES). A config file's own values override the profile's."""

    # ---- preprocessing (paper) -----------------------------------------------------------
    depth_min_m: float = 0.15
    """Depth readings nearer than this are dropped (paper: 0.15 m)."""
    depth_max_m: PositiveFloat = 1.20
    """Depth readings farther than this are dropped (paper: 1.20 m)."""
    crop_x_m: Interval = (-0.6, 0.6)
    """Pass-through range of x in the camera frame, metres (paper: [-0.6, 0.6])."""
    crop_y_m: Interval = (-0.6, 0.6)
    """Pass-through range of y in the camera frame, metres (paper: [-0.6, 0.6])."""
    plane_removal: bool = True
    """Remove the largest plane (the table) before tracking (paper: yes). Fusion keeps it."""
    plane_distance_m: PositiveFloat = 0.008
    """RANSAC inlier distance of the plane (paper: 8 mm)."""
    plane_iterations: PositiveInt = 800
    """RANSAC iterations (paper: 800)."""
    plane_voxel_m: PositiveFloat = 0.01
    """RANSAC runs on a cloud downsampled to this voxel (the full cloud takes seconds per frame)."""
    plane_min_fraction: Fraction = 0.15
    """In the first frame, only a plane holding at least this fraction of the points counts as the
    table; later frames look for it near where the tracked motion predicts it (plane_hint_*)."""
    plane_hint_m: float = 0.03
    """Later frames search the table among points within this distance of the predicted plane ..."""
    plane_hint_deg: float = 10.0
    """... and accept a plane within this angle of it."""

    # ---- tracking ------------------------------------------------------------------------
    pixel_stride: PositiveInt = 2
    """Back-project every n-th row and column for tracking (fusion uses every pixel)."""
    track_voxel_m: PositiveFloat = 0.004
    """Voxel size of the tracking cloud (fine stage); the coarse stage uses twice this."""
    normal_radius_m: PositiveFloat = 0.015
    """Radius of the normal estimation neighbourhood (at most 20 neighbours)."""
    icp_max_dist_m: PerStage = (0.03, 0.015)
    """Maximum correspondence distance of the two point-to-plane ICP stages (paper: 3 cm, 1.5 cm)."""
    icp_iterations: PerStage = (30, 30)
    """Iterations of the two ICP stages."""
    tukey_k_m: PositiveFloat = 0.02
    """Tukey loss parameter of the robust kernel (paper: k = 0.02); tracking's coarse stage (and a loop
    edge's, which runs tracking's two stages), skip edges and the refinement use it."""
    tukey_k_fine_m: float | None = 0.005
    """Tukey parameter of tracking's fine stage (None: tukey_k_m). Beyond the paper: with k = 2 cm in
    both stages the tracked orbit came out 0.3 % small (a similarity fit of the drawer cabinet's
    trajectory: scale 0.997, the data itself unbiased), residuals of a few millimetres (mixed pixels at
    depth edges, bent normals at box edges) still pulling; 5 mm in the fine stage only: refined ATE
    drawer cabinet 3.03 -> 2.0-2.2 mm, button panel 1.6 -> 1.2, bucket 2.5 -> 2.85 (docs/recon.md).
    5 mm in the coarse stage too broke the button panel's tracking (11.7 mm)."""
    min_fitness: Fraction = 0.20
    """Frames need ICP fitness above this to be fused (paper: 0.20)."""
    max_inlier_rmse_m: PositiveFloat = 0.03
    """Frames need an inlier RMSE below this to be fused (paper: 3 cm)."""
    min_points: PositiveInt = 500
    """A frame with fewer tracking points than this after cropping is dropped (too little to track)."""
    degeneracy_ratio: float = 0.001
    """A frame whose point-to-plane Hessian has an eigenvalue below this fraction of the largest is
    degenerate (ICP slides along flat views without the fitness/RMSE gate noticing): the
    constant-velocity prior is added as a soft constraint of weight ratio * largest eigenvalue, so the
    weak directions follow the prior and the well-constrained ones follow ICP."""
    max_step_m: PositiveFloat = 0.15
    """A solution more than this far from the prediction counts as a tracking failure."""
    max_step_deg: float = 20.0
    """A solution rotated more than this from the prediction counts as a tracking failure."""
    keyframe_step_m: float = 0.15
    """A new keyframe is made once the camera moved this far from the current keyframe ...
    (long baselines drift less: on a synthetic orbit 5 cm / 10 deg / 0.5 gave 5.8 mm ATE before loop
    closure, 15 cm / 30 deg / 0.3 gave 4.3 mm)"""
    keyframe_step_deg: float = 30.0
    """... or turned this much, or its fitness against the keyframe dropped below keyframe_fitness."""
    keyframe_fitness: Fraction = 0.3
    """See keyframe_step_deg."""
    relocalise_keyframes: int = 6
    """A frame that fails is retried against this many keyframes, those whose cameras lie nearest the
    predicted camera (not the most recent: on a session of several loops the nearest may be a loop
    older), then by global registration."""
    relocalise_every: PositiveInt = 5
    """The first relocalise_every frames after tracking is lost are all re-localised; after that, a
    frame whose re-localisation failed pauses it for the next relocalise_every - 1 frames (each is
    still registered to the current keyframe, and dropped when that fails): while tracking stayed
    lost every frame retried every candidate keyframe, ~25 s a frame at 640x480 (docs/recon.md,
    Bounded cost and memory)."""
    relocalise_global_every: PositiveInt = 10
    """Global registration (FPFH + RANSAC) runs for at most one frame in this many; a frame that fails
    sooner after the last one tries only the nearest keyframes. It costs seconds, and while tracking
    stayed lost every frame paid it (docs/recon.md, Bounded cost and memory)."""
    relocalise_min_fitness: Fraction = 0.6
    """A re-localisation is accepted only with at least this fitness (a wrong one derails the rest)."""
    relocalise_max_violation: Fraction = 0.05
    """A re-localisation (and a resume after dropped frames) is rejected when more than this share of
    the keyframe's points the camera could see lie in front of what it sees (free-space check,
    odometry.free_space_violation): tracked poses leave 0.1-1 %, a frame of another object posed
    onto a drawer cabinet's map 18 % (docs/recon.md, pipeline step 5)."""
    max_lost_fraction: Fraction = 0.2
    """Tracking is reported as poor (a loud warning, recorded, labels flagged) when more than this
    share of frames was re-localised or dropped."""

    # ---- loop closure (beyond the paper) -------------------------------------------------
    loop_closure: bool = True
    """Pose-graph optimisation over keyframes with loop edges (off reproduces the paper's chain)."""
    loop_max_dist_m: PositiveFloat = 0.40
    """Keyframe pairs whose cameras are closer than this are loop candidates ..."""
    loop_max_angle_deg: float = 45.0
    """... and whose viewing directions differ less than this ... (40 cm / 45 deg: more candidates on
    the synthetic orbits; a candidate still has to pass the checks below. 30 cm / 30 deg gave a mean
    ATE 0.2 mm higher on the 5 benchmark scans)"""
    loop_min_gap: int = 10
    """... and that are at least this many keyframes apart."""
    loop_min_fitness: Fraction = 0.8
    """A loop edge is kept only when its ICP fitness (at the fine distance) exceeds this ..."""
    loop_min_eig_ratio: float = 0.002
    """... and its Hessian eigenvalue ratio exceeds this (a wrong loop edge bends the whole graph).
    The flat laptop's true loops have ratios 0.003 and were refused at 0.005 (ATE 7.7 mm, 5.8-6.2 mm
    with them); the edge's information matrix already gives its weak direction little weight."""
    information_point_to_plane: bool = False
    """Information matrix of every pose-graph edge (odometry, loop, skip) from its point-to-plane
    residuals (``loop_closure.point_to_plane_information``) instead of Open3D's point-to-point
    ``get_information_matrix_from_point_clouds``, which also trusts the directions a view leaves
    free. Off by default (docs/recon.md; measured before tukey_k_fine_m): on the ground-truth benchmark's half-resolution
    drawer_cabinet_7202, three keyframe edges 12-17 mm off along such directions and one loop, it
    takes the refined ATE from 8.98 to 3.38 mm (its 10 scans: mean 2.85 -> 2.28 mm, worst 8.98 ->
    4.54), and the benchmark's 5 scans' mean from 2.19 to 2.03 mm; but the drawer cabinet, the one
    scan at the 3 mm target, measured 3.11-3.14 (2.74-3.04 without), and on the tests' fast
    quarter-resolution orbit the loop-closed ATE rose above the chain's (6.9 vs 6.2 mm; refined
    3.2 -> 4.5). Adding 0.1 x the point-to-point matrix lost most of the gain (drawer_cabinet_7202
    6.74 mm). Same cost (one KD-tree query per edge)."""
    skip_edges: tuple = (2,)
    """Extra pose-graph edges keyframe k + d -> k for each d here (empty: none), registered by
    ``loop_closure.register_skip`` and kept when they pass the loop edges' checks (loop_min_fitness,
    max_inlier_rmse_m, loop_min_eig_ratio); uncertain edges like the loops. Measured before
    tukey_k_fine_m: with the refinement's back-face culling (refine_cull_backfaces), refined ATE on the benchmark's 5 scans drawer cabinet /
    storage box / laptop / bucket / button panel 3.07 / 1.14 / 3.01 / 3.68 / 1.85 mm without them,
    2.74-3.04 / 0.94 / 2.79-2.95 / 2.40-2.63 / 1.65 with (two benchmark runs 2.86-2.94 / 0.94-0.95 /
    2.82-2.94 / 2.58-2.62 / 1.63-1.74); the benchmark's loop_closure 3.8 -> 6.6-8.4 ms a frame (loaded). k + 2 and k + 3, the loop edges'
    two-stage ICP, or every pair within the loop limits: no better (docs/recon.md). Without the
    culling they broke the laptop's refinement (11 mm)."""
    skip_iterations: PositiveInt = 10
    """ICP iterations of a skip edge: one point-to-plane stage on the coarse (2 x track_voxel_m) clouds
    at the fine distance icp_max_dist_m[-1], from the tracked relative pose."""

    # ---- frame-to-model refinement (beyond the paper) ------------------------------------
    refine: bool = True
    """After loop closure and fusion, register every frame once more against the fused model's surface
    (table removed) from its loop-closed pose; the mesh is the model, the trajectory the refined poses
    (docs/recon.md: mean synthetic ATE 6.2 -> 2.9 mm on the benchmark's 5 scans without the table
    plane, 2.6 mm with it; the bucket, 4.3 mm, still misses 3 mm, the drawer cabinet is at 2.9-3.1)."""
    refine_table: bool = True
    """The refinement also holds each frame's table points (RANSAC inliers at plane_voxel_m) to the one
    world table plane, the median of the frames' planes: it pins height and tilt of flat views
    (docs/recon.md: button panel 3.4 -> 1.8 mm, laptop 3.6 -> 2.9 mm)."""
    refine_table_voxel_m: PositiveFloat = 0.02
    """Voxel of the table points on both sides of the refinement (a plane needs few points; at
    plane_voxel_m, 1 cm, the refinement took 50 % longer for 0.05-0.1 mm less ATE; at 3 cm the
    plane held too weakly: button panel 2.7 mm)."""
    refine_max_dist_m: PositiveFloat = 0.01
    """Correspondence distance of the refinement's single point-to-plane ICP stage (the loop-closed
    poses are within millimetres of the model; 6 mm and 1 cm measured alike, two stages at 1.5 cm
    and 8 mm no better)."""
    refine_iterations: PositiveInt = 10
    """ICP iterations of the refinement (it starts within millimetres: 10 and 20 gave the same ATE on
    the laptop and button-panel scans, 10 in about 70 % of the time)."""
    refine_tukey_k_m: float | None = None
    """Tukey parameter of the refinement (None: tukey_k_m). With tukey_k_fine_m 5 mm, 5 / 10 / 20 mm
    here gave 1.88-2.02 mm on the drawer cabinet and the other 4 scans within 0.1 mm: kept at 2 cm."""
    refine_cull_backfaces: bool = True
    """Per frame, only model points whose normal faces that frame's camera centre (n . (c - p) > 0, by
    its loop-closed pose) are ICP targets (``refine.facing_camera``). The thin laptop lid's back face
    (5-9 mm behind its front face, inside the 1 cm correspondence distance) was matched: with skip
    edges the laptop's start- and end-of-orbit frames (0-4, 102-118) jumped 20-36 mm / 3 deg and its
    refined ATE was 10.9-11.1 mm, 2.8-2.9 mm culled. Without skip edges: bucket 4.33 -> 3.68 mm, the
    others within noise; on the ground-truth benchmark's half-resolution scans laptop_7101 8.72 ->
    3.27 mm, laptop_7202 4.39 -> 2.13 mm (docs/recon.md). Its target is about half the model: no
    slower."""
    refine_model_voxel_m: PositiveFloat = 0.006
    """The model surface is downsampled to this voxel before the refinement (0: not at all): the
    search tree over all of the model is built once per frame, and 6 mm measured as accurate as the
    full 4 mm surface in less than half the time."""

    # ---- pose check (beyond the paper; recon/pose_check.py) ------------------------------
    pose_check_min_fitness: Fraction = 0.8
    """Fitness limit of the pose check (share of a frame's refinement source points within
    refine_max_dist_m of the model at its final pose): the session's median - pose_check_mad_k x
    1.4826 MAD, capped at this (docs/recon.md, Pose check: clean synthetic frames 0.80-0.99, real
    tote frames 0.74-0.83, frames of non-flat scenes with a 6 % depth-scale error 0.37-0.82) ..."""
    pose_check_fitness_floor: Fraction = 0.7
    """... and at least this: below it a frame is always flagged (under every clean frame measured;
    a mostly mis-tracked scan has no good median: at 0.6 a frame 71 mm off passed)."""
    pose_check_mad_k: PositiveFloat = 4.0
    """k of the pose check's session-relative limits, median -+ k x 1.4826 MAD (KISS-ICP style):
    fitness below, median |point-to-plane residual| above (clean frames' residuals reached 3.7 MADs;
    k = 3 flagged 5 of 1020 clean frames, 4 none)."""
    pose_check_residual_floor_m: PositiveFloat = 0.001
    """The pose check's residual limit is at least this (the sensor's range noise at 0.3-0.5 m)."""
    pose_check_prior_floor_m: PositiveFloat = 0.0005
    """The prior's RMS translation error (the RMS of the session's refinement corrections: 2.4-14.6
    mm on the development scans) is at least this."""
    pose_check_prior_floor_deg: PositiveFloat = 0.05
    """The prior's RMS rotation error (the RMS of the refinement's rotation corrections: 0.19-1.6 deg)
    is at least this."""

    # ---- fusion (paper: scalable TSDF; here Open3D's VoxelBlockGrid) ---------------------
    depth_cache_mb: float = 400.0
    """Cropped depth kept in memory from tracking for fusion, up to this many MB; later frames are
    read from the session again (1.5 MB a frame at 1024x768: 266 frames; 0.6 MB at 640x480: 680).
    Bounds the memory of long sessions; re-reading costs ~10 ms a frame at 1024x768."""
    voxel_size_m: PositiveFloat = 0.004
    """TSDF voxel size."""
    trunc_voxels: PositiveFloat = 4.0
    """TSDF truncation distance in voxels."""
    weight_threshold: float = 3.0
    """Mesh extraction ignores voxels observed with less than this weight."""

    @classmethod
    def for_scene(cls, scene: str = "tabletop", **overrides) -> "ReconConfig":
        """The profile of ``scene`` with ``overrides`` over it, every value checked
        (``ReconConfig(scene=...)`` alone would label the tabletop defaults with that scene)."""
        from core.config import checked_config

        return checked_config(cls, {"scene": scene, **overrides}, "ReconConfig settings")

    def __post_init__(self):
        if self.scene not in SCENE_PROFILES:
            raise ValueError(f"scene {self.scene!r} is not one of {sorted(SCENE_PROFILES)}")
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError(f"depth_min_m ({self.depth_min_m}) must be below depth_max_m ({self.depth_max_m})")
