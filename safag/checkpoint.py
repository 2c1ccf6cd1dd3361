"""SAFAG checkpoints: one torch file holding the architecture config, the weights and metadata.

``{"format": "safag-checkpoint", "version": 1, "config": {...SafagConfig...}, "state_dict": {...},
"meta": {...}}``; training checkpoints also carry the optimiser state and step (``train``).
"""
from __future__ import annotations

import io
import re
import warnings
import zipfile
from pathlib import Path

import torch

from core.config import checked_config
from core.errors import ToolkitError
from core.io import write_bytes_atomic

from .config import SafagConfig
from .refine.config import RefineConfig, from_legacy
from .refine.hinge import HINGE_FEATURES

FORMAT = "safag-checkpoint"
# SafagConfig switches newer than the first checkpoints: a saved config without one predates it (off)
NEWER_SWITCHES = ("fixed_noise", "camera_prior", "slot_scores", "mean_pool")
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "safag_default.pt"


def save_checkpoint(path, model, meta: dict | None = None, train_state: dict | None = None, half: bool = False) -> None:
    """Write atomically (an interrupted save leaves the previous file). The model's inference
    settings (ensemble size, refiner settings, fitted hinge probe) travel in ``"post"``."""
    from core.config import config_dict

    sd = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu() for k, v in model.state_dict().items()}
    obj = {"format": FORMAT, "version": 1, "config": config_dict(model.cfg), "state_dict": sd, "meta": meta or {},
           "post": {"subsets": model.subsets, "refine": config_dict(model.refine_cfg), "hinge_probe": model.hinge_probe}}
    if train_state is not None:
        obj["train"] = train_state
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(path, buf.getvalue())


def _one_line(e: Exception, limit: int = 240) -> str:
    """torch.load's reason on one line: its multi-line weights-only essay cut to the unpickler's own reason."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    reason = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("WeightsUnpickler error:")), None)
    reason = reason or (lines[0] if lines else repr(e))
    return reason if len(reason) <= limit else reason[:limit - 3] + "..."


def read_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: checkpoint not found (train one with `python cli.py model train`)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        kind = "" if zipfile.is_zipfile(path) else "not a torch file; "
        raise ToolkitError(f"{path}: not a readable checkpoint ({kind}torch.load: {type(e).__name__}: {_one_line(e)}); "
                           "re-train or restore it") from None
    fix = "train one with `python cli.py model train`, or leave --checkpoint out for the bundled model"
    if not isinstance(obj, dict):
        raise ToolkitError(f"{path}: not a SAFAG checkpoint (it holds a {type(obj).__name__}, not the checkpoint "
                           f"dict; {fix})")
    if obj.get("format") != FORMAT:
        raise ToolkitError(f"{path} [format]: not a SAFAG checkpoint (format {obj.get('format')!r}, expected "
                           f"{FORMAT!r}; {fix})")
    for key in ("config", "state_dict"):
        if key not in obj:
            raise ToolkitError(f"{path} [{key}]: missing (a SAFAG checkpoint holds \"config\" and \"state_dict\"; "
                               f"{fix})")
        if not isinstance(obj[key], dict):
            raise ToolkitError(f"{path} [{key}]: must be a dict, got {type(obj[key]).__name__} ({fix})")
    bad = sorted(str(k) for k, v in obj["state_dict"].items() if not isinstance(v, torch.Tensor))
    if bad:
        raise ToolkitError(f"{path} [state_dict.{bad[0]}]: not a tensor ({len(bad)} such entries; {fix})")
    saved_config(obj["config"], path)  # unknown or unusable settings: refused here, naming the key
    return obj


def saved_config(config: dict, path=None) -> SafagConfig:
    """A SafagConfig saved as JSON-like dict (a checkpoint's "config", a run's config.json "model");
    switches it predates (NEWER_SWITCHES) are off. Every key and value is checked as a config file's
    (core.config.checked_config): a problem is a ToolkitError naming ``path`` and the key."""
    source = f"{path} [config]" if path is not None else "SafagConfig [config]"
    if not isinstance(config, dict):
        raise ToolkitError(f"{source}: must be a dict of SafagConfig settings, got {type(config).__name__}")
    return checked_config(SafagConfig, {**{k: False for k in NEWER_SWITCHES}, **config}, source)


def float_state_dict(obj: dict) -> dict:
    """A checkpoint dict's weights in fp32 (a released checkpoint may store fp16)."""
    return {k: v.float() if v.is_floating_point() else v for k, v in obj["state_dict"].items()}


def load_checkpoint(path=None, device: str = "cpu"):
    """(model in eval mode on ``device``, checkpoint dict)."""
    from .net import SAFAG

    path = path or DEFAULT_CHECKPOINT
    obj = read_checkpoint(path)
    try:
        model = SAFAG(saved_config(obj["config"], path))
    except ToolkitError:
        raise
    except Exception as e:  # a known key with an unusable value (a string width, a negative count, ...)
        raise ToolkitError(f"{path} [config]: cannot build the model from its settings "
                           f"({type(e).__name__}: {str(e)[:200]})") from None
    try:
        model.load_state_dict(float_state_dict(obj))
    except RuntimeError as e:
        raise ToolkitError(f"{path} [state_dict]: weights do not match its config ({str(e)[:200]})") from None
    post = obj.get("post") or {}  # checkpoints older than the refiner: default settings, no hinge probe
    try:
        if "refine" in post:
            model.refine_cfg = checked_config(RefineConfig, post["refine"], f"{path} [post.refine]")
            model.subsets = post.get("subsets", 4)
        else:  # saved before the refiner: its post-step settings, translated
            model.subsets, model.refine_cfg = from_legacy(post.get("config", {}), f"{path} [post.config]")
    except ToolkitError as e:
        raise ToolkitError(f"{path}: inference settings: {e}") from None
    if not isinstance(model.subsets, int) or isinstance(model.subsets, bool) or model.subsets < 1:
        raise ToolkitError(f"{path} [post.subsets]: expected an integer >= 1, got {model.subsets!r}")
    model.hinge_probe = post.get("hinge_probe")
    if model.hinge_probe is not None and model.hinge_probe.get("features") != HINGE_FEATURES:
        warnings.warn(f"{path or DEFAULT_CHECKPOINT}: its hinge probe was fitted on other door features "
                      f"({model.hinge_probe.get('features', 'the 10 x 3 histogram')}); the door step is off until "
                      f"`python cli.py model calibrate --checkpoint {path or DEFAULT_CHECKPOINT}`")
        model.hinge_probe = None
    return model.to(device).eval(), obj

