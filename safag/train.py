"""Training: ``run(out_dir, ...)`` trains SAFAG on a dataset cache, resumable.

OUT/config.json       resolved SafagConfig + TrainConfig + data path (written before step 1)
OUT/last.pt           training checkpoint (weights, optimiser, step, RNG), every ckpt_every steps
OUT/safag.pt          final weights + config (what `model test` and safag.load_model read)
OUT/train_log.jsonl   one line per log_every steps: step, time, loss parts; and every val_every steps
                      step and "val": the network's mean errors on the val sets' subsets (the val curve)

Under torchrun (several processes, GPUs or nodes; docs/model.md) each rank trains its share of every global
batch through DistributedDataParallel; rank 0 alone reads and writes OUT/ (safag/distributed.py).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from core.config import config_dict
from core.errors import ToolkitError
from core.io import write_json_atomic, write_text_atomic

from . import distributed
from .checkpoint import NEWER_SWITCHES, float_state_dict, read_checkpoint, save_checkpoint, saved_config
from .config import SafagConfig, TrainConfig
from .data import load_npz
from .losses import total_loss
from .net import SAFAG


is_main_process = distributed.is_main_process  # rank 0 or the only process (the CLI's progress bar)


def batch_tensors(data: dict, idx: np.ndarray, n_points: int, rng: np.random.Generator, device="cpu",
                  share: slice = slice(None)):
    """Points (B, n_points, 3) (a random subset of each stored sample), R (B,3,3), t (B,3), cls (B,) of the
    samples ``idx[share]``. The subsets are drawn for all of ``idx`` whatever ``share``, so every rank's
    ``rng`` stays the one process's."""
    sel = np.stack([rng.choice(data["points"].shape[1], n_points, replace=data["points"].shape[1] < n_points)
                    for _ in idx])[share]
    idx = idx[share]
    pts = np.take_along_axis(data["points"][idx], sel[..., None], axis=1)
    T = data["T_cp"][idx]
    f = lambda a, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)
    return f(pts), f(T[:, :3, :3]), f(T[:, :3, 3]), f(data["cls"][idx], torch.int64)


def _lr(step: int, tcfg: TrainConfig) -> float:
    warm = min(1.0, (step + 1) / 50)  # short linear warm-up, then cosine to 5%
    return float(tcfg.lr * warm * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(step, tcfg.steps) / tcfg.steps))))


def run(out_dir, data_path, cfg: SafagConfig = SafagConfig(), tcfg: TrainConfig | None = None,
        device: str = "cpu", resume: bool = False, progress=None, time_limit_s: float | None = None,
        init=None) -> dict:
    """Train for ``tcfg.steps`` steps (default TrainConfig()), or with ``resume`` continue OUT/last.pt
    with the run's saved settings to ``tcfg.steps`` (``tcfg`` None: the run's own planned steps).

    ``init``: a SAFAG checkpoint whose weights start the run (fine-tuning); its architecture must be
    ``cfg``'s (settings that only change training, such as ``fixed_noise``, may differ).

    ``progress(step, total, parts)`` is called after every step. Stops early (after saving) when
    ``time_limit_s`` has passed. Returns a summary dict.

    Under torchrun (WORLD_SIZE > 1) every rank draws the same global batch of ``tcfg.batch_size``
    samples from the same seeded stream and trains its share of it (distributed.rank_slice); the loss
    parts are the means over ranks (the global batch's), on every rank; rank 0 alone reads OUT/ and
    ``init`` and writes OUT/; rank 0's ``time_limit_s`` clock decides the early stop for all."""
    if device == "cuda" and not torch.cuda.is_available():
        raise ToolkitError("--device cuda: no CUDA device is available here; use --device cpu")
    with distributed.process_group(device) as world:
        return _run(world, Path(out_dir), data_path, cfg, tcfg, resume, progress, time_limit_s, init)


def saved_train_config(saved: dict) -> TrainConfig:
    """A run's saved TrainConfig; one saved before the candidate and distance settings existed trained
    winner-takes-all on the chordal distance (its weight was called w_wta)."""
    old = {"candidate_loss": "min", "rot_distance": "chordal"} if "candidate_loss" not in saved else {}
    saved = {("w_cand" if k == "w_wta" else k): v for k, v in saved.items()}
    return TrainConfig(**{**old, **saved})


def _starting_point(out: Path, cfg: SafagConfig, tcfg: TrainConfig, resume: bool, init) -> tuple:
    """What OUT/ (and ``init``) say the run starts from: (cfg, tcfg, training checkpoint or None,
    config.json or None, --init weights or None); a folder holding a run without ``resume`` is refused."""
    last = out / "last.pt"
    ck = saved = None
    if resume:
        ck = read_checkpoint(last)
        saved = json.loads((out / "config.json").read_text())
        cfg = saved_config(saved["model"])
        tcfg = saved_train_config({**saved["train"], **({"steps": tcfg.steps} if tcfg is not None else {})})
    elif last.exists():
        raise ToolkitError(f"{last}: a training run is already here; pass --resume to continue it or choose a new --out")
    tcfg = tcfg if tcfg is not None else TrainConfig()
    init_sd = _init_weights(init, cfg) if init is not None and not resume else None
    return cfg, tcfg, ck, saved, init_sd


def _run(world, out: Path, data_path, cfg, tcfg, resume, progress, time_limit_s, init) -> dict:
    """``run`` as this process of ``world`` (distributed.World: one process, or one rank under torchrun)."""
    device = world.device
    data = load_npz(data_path)
    last = out / "last.pt"
    cfg, tcfg, ck, saved, init_sd = distributed.from_rank0(lambda: _starting_point(out, cfg, tcfg, resume, init),
                                                           world)
    torch.set_num_threads(tcfg.threads)
    share = distributed.rank_slice(tcfg.batch_size, world)  # refused here, before anything is written
    if resume:
        init = saved.get("init")  # the run's own start, kept in config.json
    # modules the --init checkpoint predates start silenced (zero output) and may learn at a lower rate
    silenced = saved.get("silenced", []) if resume else [] if init_sd is None else \
        [n for n, sw in MODULE_SWITCH.items() if getattr(cfg, sw) and not any(k.startswith(n + ".") for k in init_sd)]
    fingerprint = data_fingerprint(data)
    if resume and saved.get("data_fingerprint", fingerprint) != fingerprint:
        raise ToolkitError(f"{data_path}: not the training set this run started on (its fingerprint differs from "
                           f"{out / 'config.json'}'s); regenerate it with the same code and seeds, or start a new --out")
    if world.main:
        # the --init checkpoint's record, kept: its file may be replaced (a release overwrites the bundled one)
        init_meta = saved.get("init_meta") if resume else None if init is None else read_checkpoint(init).get("meta", {})
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "config.json", {"model": config_dict(cfg), "train": config_dict(tcfg),
                                                "data": str(data_path), "n_samples": int(len(data["cls"])),
                                                "data_fingerprint": fingerprint,
                                                "init": None if init is None else str(init), "init_meta": init_meta,
                                                "silenced": silenced})
    torch.manual_seed(tcfg.seed)
    model = SAFAG(cfg).to(device)
    named = list(model.named_parameters())
    new = [p for n, p in named if n.split(".")[0] in silenced]
    if new and tcfg.new_module_lr_scale != 1.0:
        groups = [{"params": [p for n, p in named if n.split(".")[0] not in silenced]},
                  {"params": new, "lr_scale": tcfg.new_module_lr_scale}]
    else:
        groups = [{"params": [p for _, p in named]}]
    opt = torch.optim.AdamW(groups, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    step, elapsed0 = 0, 0.0
    rng = np.random.default_rng(tcfg.seed)
    if init_sd is not None:
        _load_init(model, init_sd, init)
    if resume:
        model.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["train"]["optimizer"])
        step, elapsed0 = int(ck["train"]["step"]), float(ck["train"]["elapsed_s"])
        rng.bit_generator.state = json.loads(ck["train"]["np_rng"])
        torch.set_rng_state(ck["train"]["torch_rng"])
    model.train()
    # the ablation without symmetry-aware losses leaves the axis and mirror heads out of the loss
    net = distributed.data_parallel(model, world, find_unused_parameters=not cfg.symmetry_aware)
    t0 = time.time()
    log = open(out / "train_log.jsonl", "a") if world.main else None

    def save_train():  # rank 0 only; `model` is the plain module (DDP's .module): what load_model reads
        state = {"optimizer": opt.state_dict(), "step": step, "elapsed_s": elapsed0 + time.time() - t0,
                 "np_rng": json.dumps(rng.bit_generator.state), "torch_rng": torch.get_rng_state()}
        save_checkpoint(last, model, train_state=state)

    def save_final():  # rank 0 only
        elapsed = elapsed0 + time.time() - t0
        meta = {"steps": step, "train_time_s": round(elapsed, 1), "data": str(data_path), "train": config_dict(tcfg)}
        if world.distributed:
            meta["processes"] = world.size
        t_fit = time.time()
        model.hinge_probe = fit_post(data, _probe_set(data_path))
        meta["post_fit_s"] = round(time.time() - t_fit, 1)
        save_checkpoint(out / "safag.pt", model, meta=meta)
        return elapsed

    parts = {}
    p_sample = sample_weights(data["cls"], tcfg.class_weights)
    val_sets = val_subsets(tcfg.val_per_class) if world.main and tcfg.val_every > 0 else {}
    with distributed.termination_as_interrupt(world):  # SIGTERM saves as Ctrl-C does
        try:
            while step < tcfg.steps:
                for g in opt.param_groups:
                    g["lr"] = _lr(step, tcfg) * g.get("lr_scale", 1.0)
                idx = rng.choice(len(data["cls"]), tcfg.batch_size, replace=False, p=p_sample)
                pts, R, t, cls = batch_tensors(data, idx, cfg.n_points, rng, device, share)
                outp = net(pts, cls)
                # a rank's share needs the global batch's classes for its class-averaged terms (losses.total_loss)
                batch_cls = torch.as_tensor(data["cls"][idx], dtype=torch.int64, device=device) \
                    if world.distributed else None
                loss, parts = total_loss(outp, pts, R, t, cls, cfg, tcfg, step, batch_cls)
                parts = distributed.mean_over_ranks(parts, world)
                if not np.isfinite(parts["loss"]):  # the global batch's loss: every rank stops at the same step
                    raise ToolkitError(f"training diverged at step {step} (loss {parts['loss']}); lower --lr or resume from {last}")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
                opt.step()
                step += 1
                if log is not None and (step % tcfg.log_every == 0 or step == tcfg.steps):
                    log.write(json.dumps({"step": step, "time_s": round(elapsed0 + time.time() - t0, 1), **parts}) + "\n")
                    log.flush()
                if world.main and step % tcfg.ckpt_every == 0:
                    save_train()
                if log is not None and val_sets and step % tcfg.val_every == 0:
                    log.write(json.dumps({"step": step, "val": val_point(model, val_sets)}) + "\n")
                    log.flush()
                    model.train()
                if progress:
                    progress(step, tcfg.steps, parts)
                if time_limit_s is not None and distributed.rank0_decides(time.time() - t0 > time_limit_s, world):
                    break
        except KeyboardInterrupt:
            if world.main:
                with distributed.deaf_to_interrupts(world):
                    save_train()  # an interrupted run resumes from here ...
                    save_final()  # ... and its weights so far are usable
            raise
        finally:
            if log is not None:
                log.close()
    if world.main:
        save_train()
        elapsed = save_final()
        write_text_atomic(out / "done.txt", f"{step} steps, {elapsed:.0f} s\n")
    else:
        elapsed = elapsed0 + time.time() - t0
    return {"steps": step, "time_s": elapsed, "last": parts, "checkpoint": str(out / "safag.pt")}


def val_subsets(per_class: int) -> dict:
    """The first ``per_class`` samples of each class of the val sets `model data` wrote ({} when absent)."""
    from .data import per_class_subset, val_set_paths

    return {split: per_class_subset(load_npz(path), per_class) for split, path in val_set_paths().items() if path.is_file()}


def val_point(model, sets: dict) -> dict:
    """The validation curve's point: mean rotation error over the classes (strict and SAFAG protocol,
    deg) of the network on one draw of each sample, per val set."""
    from . import evaluate

    out = {}
    for split, d in sets.items():
        T, _ = evaluate.predict_dataset(model, d, post=False)
        m = evaluate.score(T, d)["mean"]
        out[split] = {"rot_err_deg": round(m["rot_err_deg"], 3), "rot_err_safag_deg": round(m["rot_err_safag_deg"], 3)}
    return out


def data_fingerprint(data: dict) -> str:
    """sha256 of a training set's points, poses and classes: a resumed run must see the same samples."""
    import hashlib

    h = hashlib.sha256()
    for key in ("points", "T_cp", "cls"):
        h.update(np.ascontiguousarray(data[key]).tobytes())
    return h.hexdigest()


def _probe_set(data_path, probe=None) -> dict | None:
    """The probe set: ``probe``, else probe_doors.npz beside the training set when `model data` wrote it."""
    from .data import probe_path

    path = Path(probe) if probe is not None else (probe_path(data_path) if data_path is not None else None)
    if path is None or (probe is None and not path.is_file()):
        return None
    return load_npz(path)


def hinge_samples(data: dict, extra: dict | None = None) -> tuple:
    """(points list, true rotations (S, 3, 3)) of the samples of the classes the hinge probe serves
    (core/gapart.py: "hinge") in the training set and ``extra`` (the probe set): what it is fitted on."""
    from core.gapart import CLASSES

    ks = [c.id - 1 for c in CLASSES if "hinge" in c.refine]
    k = ks[0] if ks else -1
    pool = [d for d in (data, extra) if d is not None]
    pts = [d["points"][i] for d in pool for i in np.nonzero(d["cls"] == k)[0]]
    R = np.concatenate([d["T_cp"][d["cls"] == k, :3, :3] for d in pool]) if pts else np.zeros((0, 3, 3))
    return pts, R


def fit_post(data: dict, extra: dict | None = None) -> dict | None:
    """The hinge-side probe (safag/refine/hinge.py) fitted on ``hinge_samples`` (all their stored
    points); None when there are fewer than 20."""
    from .refine.hinge import fit_hinge_probe

    pts, R = hinge_samples(data, extra)
    if len(pts) < 20:
        return None
    return fit_hinge_probe(pts, R)


def calibrate(checkpoint, data_path, out=None, probe=None) -> dict:
    """Give an already trained ``checkpoint`` the refiner: today's default settings (RefineConfig(),
    a 4-draw ensemble) and the hinge probe fitted on the doors of ``data_path`` (its training set) and of the probe set
    (``probe``, default probe_doors.npz beside the training set if present); write it (to ``out``,
    default in place). Returns the probe."""
    from .checkpoint import load_checkpoint
    from .refine import RefineConfig

    model, obj = load_checkpoint(checkpoint)
    model.subsets, model.refine_cfg = 4, RefineConfig()
    model.hinge_probe = fit_post(load_npz(data_path), _probe_set(data_path, probe))
    if model.hinge_probe is None:
        raise ToolkitError(f"{data_path}: fewer than 20 door samples to fit the hinge probe on")
    meta = {**obj.get("meta", {}), "post_fit_data": str(data_path)}
    save_checkpoint(out or checkpoint, model, meta=meta, train_state=obj.get("train"))
    return model.hinge_probe


def sample_weights(cls: np.ndarray, class_weights) -> np.ndarray | None:
    """Per-sample probabilities (S,) giving class k the share ``class_weights[k]`` of the batches
    (whatever its sample count); None for uniform sampling (``class_weights`` empty)."""
    if not class_weights:
        return None
    w = np.asarray(class_weights, float)
    if w.ndim != 1 or len(w) <= int(cls.max()) or np.any(w < 0) or w[np.unique(cls)].sum() <= 0:
        raise ToolkitError(f"train.class_weights needs one weight >= 0 per class index (0..{int(cls.max())}), got {list(w)}")
    counts = np.bincount(cls, minlength=len(w))
    p = w[cls] / np.maximum(counts[cls], 1)
    return p / p.sum()


def _init_weights(path, cfg: SafagConfig) -> dict:
    """The state dict of checkpoint ``path``, refused (naming the field) when its architecture differs."""
    obj = read_checkpoint(path)
    mine, theirs = config_dict(cfg), config_dict(saved_config(obj["config"]))
    for k, v in mine.items():
        if k not in INIT_MAY_DIFFER and theirs[k] != v:
            raise ToolkitError(f"{path}: --init checkpoint has {k}={theirs[k]!r}, the run's config has {v!r}; "
                               "use the same model settings as the checkpoint")
    return float_state_dict(obj)


def _load_init(model, state_dict: dict, path) -> None:
    """Load ``state_dict``; modules the checkpoint predates (ADDED_MODULES) are silenced (their output
    layer zeroed) so the run starts from the checkpoint's own predictions."""
    missing, unexpected = model.load_state_dict(state_dict, strict=False)
    bad = [k for k in missing if not k.startswith(tuple(m + "." for m in ADDED_MODULES))] + list(unexpected)
    if bad:
        raise ToolkitError(f"{path}: --init weights do not match the model ({', '.join(bad[:5])})")
    for name in ADDED_MODULES:
        if any(k.startswith(name + ".") for k in missing):
            model.silence(name)


# optional modules newer than some checkpoints, and the SafagConfig switch of each
MODULE_SWITCH = {"camera_embed": "camera_prior", "slot_logits": "slot_scores", "mean_embed": "mean_pool"}
ADDED_MODULES = tuple(MODULE_SWITCH)


# SafagConfig fields an --init checkpoint may differ in: training-only settings, and modules it predates
INIT_MAY_DIFFER = NEWER_SWITCHES + ("beta", "n_eq", "symmetry_aware", "chamfer_tau")


def load_recipe(path=None, **train_overrides) -> tuple:
    """(SafagConfig, TrainConfig) from a JSON file ``{"model": {...}, "train": {...}}`` (either part
    optional; unknown keys are an error naming the file), then ``train_overrides`` (None = keep)."""
    from core.config import checked_config
    from core.io import read_json

    spec = read_json(path, "training config") if path is not None else {}
    if not isinstance(spec, dict) or set(spec) - {"model", "train"}:
        raise ToolkitError(f"{path}: a training config holds {{\"model\": {{...}}, \"train\": {{...}}}}")
    for part in ("model", "train"):
        if not isinstance(spec.get(part, {}), dict):
            raise ToolkitError(f"{path} [{part}]: must be an object of setting -> value")
    cfg = checked_config(SafagConfig, spec.get("model", {}), f"{path} [model]")
    tcfg = checked_config(TrainConfig, {**spec.get("train", {}),
                                        **{k: v for k, v in train_overrides.items() if v is not None}},
                          f"{path} [train]")
    if cfg.layer not in ("hypers3", "hs"):
        raise ToolkitError(f"{path}: model.layer must be 'hypers3' or 'hs', got {cfg.layer!r}")
    from .geometry import ROT_DISTANCES
    from .losses import CANDIDATE_LOSSES

    for key, allowed in (("candidate_loss", CANDIDATE_LOSSES), ("rot_distance", tuple(ROT_DISTANCES))):
        if getattr(tcfg, key) not in allowed:
            raise ToolkitError(f"{path}: train.{key} must be one of {', '.join(allowed)}, got {getattr(tcfg, key)!r}")
    return cfg, tcfg
