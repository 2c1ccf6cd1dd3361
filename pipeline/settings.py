"""Every stage's settings resolved in one place, with the one rule that ties them together: a stage
with scene profiles (gt object, gt labels) follows recon's scene unless its own settings name one.

The CLI's stage commands, `run`, batch manifests and `build_stages` all resolve settings here.
"""
from __future__ import annotations

from pathlib import Path

from core.config import checked_config, read_config_file

STAGE_CONFIGS = ("recon", "object", "part", "labels", "eval")  # the stages with a settings object


def stage_config_class(stage: str):
    """The settings class of ``stage`` (one of STAGE_CONFIGS)."""
    if stage == "recon":
        from recon.config import ReconConfig
        return ReconConfig
    if stage == "eval":
        from eval import EvalConfig
        return EvalConfig
    from gt_tools import config as g
    return {"object": g.ObjectConfig, "part": g.PartConfig, "labels": g.LabelConfig}[stage]


def stage_settings(values: dict, sources: dict | None = None, scene: str | None = None,
                   recon_scene: str | None = None, stages: tuple = STAGE_CONFIGS) -> dict:
    """Checked settings objects {stage: config} for ``stages`` from ``values`` {stage: {setting: value}}
    (a stage left out gets its defaults).

    ``scene`` (a ``--scene`` option) sets the profile of every stage that has profiles, over the
    values. Otherwise a gt stage with profiles that names none takes recon's scene: the one recon's
    values name, else ``recon_scene`` (the scene recon already ran with, e.g.
    ``core.formats.recon_scene``; recon's own default then too), else recon's default. ``sources`` {stage: "file.json"} names where
    each stage's values came from, for error messages. A problem is a ToolkitError naming it."""
    sources = sources or {}
    recon_values = dict(values.get("recon") or {})
    if scene is not None:
        recon_values["scene"] = scene
    elif recon_scene is not None:
        recon_values.setdefault("scene", recon_scene)
    recon = checked_config(stage_config_class("recon"), recon_values, sources.get("recon", "recon settings"))
    out = {}
    for stage in stages:
        if stage == "recon":
            out[stage] = recon
            continue
        cls, v = stage_config_class(stage), dict(values.get(stage) or {})
        if getattr(cls, "PROFILES", None):
            v = {**v, "scene": scene} if scene is not None else {"scene": recon.scene, **v}
        out[stage] = checked_config(cls, v, sources.get(stage, f"{stage} settings"))
    return out


def stage_settings_from_files(paths: dict, scene: str | None = None, recon_scene: str | None = None) -> dict:
    """``stage_settings`` of the stages in ``paths`` {stage: JSON file or None (defaults)}."""
    values = {st: read_config_file(Path(p)) for st, p in paths.items() if p is not None}
    return stage_settings(values, {st: str(p) for st, p in paths.items() if p is not None}, scene=scene,
                          recon_scene=recon_scene, stages=tuple(paths))
