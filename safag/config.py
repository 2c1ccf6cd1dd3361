"""SAFAG settings: the architecture (paper values are the defaults) and the training recipe."""
from __future__ import annotations

from dataclasses import dataclass

from core.config import PositiveFloat, PositiveInt


@dataclass(frozen=True)
class SafagConfig:
    """Network and loss settings. Defaults are the paper's (3D-GCN/HS-Pose widths, K=64, N_eq=36,
    beta=10, N=1024 points); the bundled checkpoint's own values are saved inside it."""
    n_points: PositiveInt = 1024                     # input points per part (sampled/padded to this)
    widths: tuple = (128, 128, 256, 256, 512)  # surface layer, HS, [pool], HS, HS, [pool], HS
    n_neighbors: PositiveInt = 10                    # M, neighbours per point in every graph layer
    support_num: PositiveInt = 7                     # 3D-GCN support directions per kernel
    pool_rate: PositiveInt = 4                       # points kept 1 in pool_rate at each pool
    layer: str = "hypers3"                   # "hypers3" (the paper) or "hs" (plain HS-Pose layer)
    power_iters: int = 8                     # power-iteration steps for the local principal direction
    head_dim: PositiveInt = 512                      # point-feature (global) width
    n_candidates: PositiveInt = 64                   # K rotation candidates
    noise_dim: int = 32                      # noise vector length per candidate
    n_eq: PositiveInt = 36                           # N_eq equivalent poses about a predicted axis
    beta: float = 10.0                       # soft-minimum sharpness
    symmetry_aware: bool = True              # False: the plain-angle ablation for every class
    pca_canonical: bool = True               # rotate the input into its PCA frame first (docs/model.md)
    chamfer_tau: float = 0.05                # mirror-consistency score scale (normalised units)
    fixed_noise: bool = True                 # training uses the fixed noise buffer too (docs/model.md)
    camera_prior: bool = True                # the camera's up and view directions are an input (docs/model.md)
    slot_scores: bool = True                 # each candidate slot's score also gets a logit from the feature
    mean_pool: bool = True                   # the point feature also gets the mean over points (docs/model.md)


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe. The bundled checkpoint's values are in its model card."""
    steps: PositiveInt = 2000
    batch_size: PositiveInt = 16
    lr: PositiveFloat = 1e-3
    weight_decay: float = 1e-4
    warmup_axis_steps: int = 300             # axis classes: try x, y, z and keep the best this long
    w_trans: float = 1.0
    w_cand: float = 1.0                      # the K candidates' loss (candidate_loss)
    candidate_loss: str = "mean"             # "mean" over K of each one's symmetric loss (the paper's) or "min" (winner-takes-all)
    rot_distance: str = "angle"              # "angle" in radians (the paper's) or "chordal" (1 - cos) / 2
    w_score: float = 0.1                     # candidate-score cross-entropy towards the best one
    w_expect: float = 1.0                    # score-weighted expected candidate loss (trains the scores)
    w_div: float = 0.05                      # candidate diversity
    w_chamfer: float = 0.1                   # mirror-plane Chamfer term
    ckpt_every: PositiveInt = 100
    log_every: PositiveInt = 10
    val_every: int = 1000                    # score the network on the val sets' subsets every this many steps (0: never)
    val_per_class: PositiveInt = 20          # samples per class of each val set for that curve (one draw, no refiner)
    new_module_lr_scale: float = 1.0         # --init: modules the checkpoint predates learn at this x lr
    class_weights: tuple = ()                # per class index (GAPart id - 1): relative sampling weight; () = uniform
    seed: int = 0
    threads: PositiveInt = 1                         # 1: on a shared 2-core machine 2 threads ran 7-10x slower
