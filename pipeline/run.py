"""`run`: recon, gt object, gt part(s), gt labels and eval in one go, skipping current stages.

Each stage's stamp (pipeline/stamps.py) sits next to its outputs: recon/.stamp-recon.json,
gt/.stamp-object.json, gt/.stamp-part-NAME.json (not in gt/parts/: every JSON there is read as a
part), gt/.stamp-labels.json, eval/.stamp-eval.json.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.config import config_dict
from core.errors import ToolkitError
from core.gapart import get_class
from core.lock import session_lock
from core.formats import Session

from .settings import STAGE_CONFIGS, stage_settings
from .stamps import Stage, code_digest, json_digest, portable, run_stages

PART_KEYS = ("annotation", "link", "mesh", "picks", "extract")
GROUPS = ("recon", "gt", "eval")  # the chain's three steps: recon; gt object, parts and labels; eval


@dataclass(frozen=True)
class PartSpec:
    """One ``--part NAME:CLASS[:key=value...]`` (keys: annotation, link, mesh, picks, extract)."""
    name: str
    cls: str
    annotation: Path | None = None
    link: str | None = None
    mesh: Path | None = None
    picks: Path | None = None
    extract: Path | None = None

    def files(self) -> list[Path]:
        return [p for p in (self.annotation, self.mesh, self.picks, self.extract) if p is not None]


def _resolve(value: str, session_dir: Path) -> Path:
    """A relative path is taken from the working directory if it exists there, else from the session."""
    p = Path(value)
    if p.is_absolute() or p.exists():
        return p
    return Path(session_dir) / p


def parse_part(spec: str, session_dir: Path) -> PartSpec:
    """Parse ``NAME:CLASS[:key=value...]``. With no source given, the part's box comes from the
    session's reference/link_annotation_gapartnet.json (link NAME) if that file exists, else its
    mesh from reference/parts/NAME.ply."""
    bits = spec.split(":")
    if len(bits) < 2 or not bits[0] or not bits[1]:
        raise ToolkitError(f"--part {spec!r}: expected NAME:CLASS[:key=value...], e.g. "
                           "drawer_0:slider_drawer:annotation=reference/link_annotation_gapartnet.json:link=drawer_0")
    cls = get_class(bits[1]).name
    kv = {}
    for b in bits[2:]:
        k, eq, v = b.partition("=")
        if not eq or k not in PART_KEYS or not v:
            raise ToolkitError(f"--part {spec!r}: {b!r} is not key=value with a key in {', '.join(PART_KEYS)}")
        kv[k] = v
    paths = {k: _resolve(v, session_dir) for k, v in kv.items() if k != "link"}
    if not {"annotation", "mesh", "extract"} & set(kv):
        ann = Path(session_dir) / "reference" / "link_annotation_gapartnet.json"
        if ann.is_file():
            paths["annotation"] = ann
        else:
            paths["mesh"] = Path(session_dir) / "reference" / "parts" / f"{bits[0]}.ply"
    if "annotation" in paths and "link" not in kv:
        kv["link"] = bits[0]
    if sum(k in paths for k in ("annotation", "mesh", "extract")) != 1:
        raise ToolkitError(f"--part {spec!r}: give exactly one of annotation=, mesh=, extract=")
    for k, p in paths.items():
        if not p.is_file():
            raise ToolkitError(f"--part {spec!r}: {k} file {p} not found")
    return PartSpec(bits[0], cls, link=kv.get("link"), **paths)


def parts_from_annotation(session_dir: Path) -> list[PartSpec]:
    """One part per GAPart link of the session's reference/link_annotation_gapartnet.json."""
    from core.io import read_json

    path = Path(session_dir) / "reference" / "link_annotation_gapartnet.json"
    if not path.is_file():
        raise ToolkitError(f"{path} not found: give the session's parts (NAME:CLASS[:key=value...])")
    links = read_json(path, "GAPartNet link annotation")
    if not isinstance(links, list):
        raise ToolkitError(f"{path}: expected a list of links (CONVENTIONS.md)")
    specs = [PartSpec(e["link_name"], get_class(e["category"]).name, annotation=path, link=e["link_name"])
             for e in links if isinstance(e, dict) and e.get("is_gapart")]
    if not specs:
        raise ToolkitError(f"{path}: no link with \"is_gapart\": true")
    return specs


def build_stages(session_dir: Path, reference: Path, parts: list[PartSpec], picks: Path | None = None,
                 checkpoint: Path | None = None, configs: dict | None = None, progress=None,
                 predictions: tuple = ()) -> list:
    """The five stages (one per part for `gt part`) with their inputs, outputs and settings: the
    first is recon, the last eval, the others gt (GROUPS). ``predictions``: files eval scores beside
    the model (`eval --predictions`).

    ``configs``: optional resolved settings {"recon", "object", "part", "labels", "eval"}; defaults
    otherwise. ``progress(iterable, desc, total)`` wraps loops for a progress bar."""
    import gt_tools
    import recon

    import eval as evaluation

    root = Path(session_dir)
    s = Session.load(root)
    configs = configs or {}
    missing = tuple(st for st in STAGE_CONFIGS if st not in configs)  # defaults, following recon's scene
    cfg = {**stage_settings({}, recon_scene=configs["recon"].scene if "recon" in configs else None,
                            stages=missing), **configs}
    capture = [s.json_path] + [root / f[k] for f in s.frames for k in ("color", "depth")]
    capture_digest = json_digest({k: s.data.get(k) for k in ("depth_camera", "color_camera", "T_kc", "frames")})
    recon_out = [root / "recon" / "trajectory.json", root / "recon" / "mesh.ply"]
    code = {"recon": code_digest("core", "recon"), "gt": code_digest("core", "recon", "gt_tools"),
            "eval": code_digest("core", "eval", "safag")}
    gt = root / "gt"

    def bar(desc):
        return (lambda it: progress(it, desc, len(it))) if progress else None

    def recon_progress():
        if not progress:
            return None
        state = {}

        def cb(stage, done, total):  # recon reports (stage, done, total) after each frame
            if state.get("stage") != stage:
                if state.get("bar") is not None:
                    state["bar"].close()
                state.update(stage=stage, bar=progress(None, f"recon {stage}", total))
            if state["bar"] is not None:
                state["bar"].update(1)
        return cb

    stages = [
        Stage("recon", root / "recon" / ".stamp-recon.json",
              lambda: recon.run(root, cfg["recon"], progress=recon_progress()),
              inputs=[p for p in capture if p != s.json_path], outputs=recon_out,
              params={"capture": capture_digest, "config": config_dict(cfg["recon"]), "code": code["recon"]}, root=root),
        Stage("gt object", gt / ".stamp-object.json",
              lambda: gt_tools.run_object(root, reference, picks, cfg["object"], progress=bar("gt object")),
              inputs=recon_out + [reference] + ([picks] if picks else []), outputs=[gt / "object.json"],
              params={"reference": portable(reference, root), "picks": picks and portable(picks, root),
                      "config": config_dict(cfg["object"]), "code": code["gt"]}, root=root),
    ]
    for p in parts:
        needs_object = p.annotation is None  # a mesh or an extract is placed through the object's pose
        stages.append(Stage(
            f"gt part {p.name}", gt / f".stamp-part-{p.name}.json",
            lambda p=p: gt_tools.run_part(root, p.name, p.cls, gapartnet=p.annotation, link=p.link, mesh_path=p.mesh,
                                          picks_path=p.picks, extract=p.extract, cfg=cfg["part"]),
            inputs=p.files() + ([gt / "object.json"] if needs_object else []), outputs=[gt / "parts" / f"{p.name}.json"],
            params={"spec": {k: v if v is None or k in ("name", "cls", "link") else portable(v, root)
                             for k, v in p.__dict__.items()}, "config": config_dict(cfg["part"]), "code": code["gt"]},
            root=root))

    def labels_stage():  # built after the parts ran: it reads every part defined in gt/parts/
        part_files = sorted((gt / "parts").glob("*.json"))
        names = [f.stem for f in part_files]
        return Stage("gt labels", gt / ".stamp-labels.json",
                     lambda: gt_tools.run_labels(root, cfg["labels"], progress=bar("gt labels")),
                     inputs=[root / "recon" / "trajectory.json", gt / "object.json", reference, gt / "review.json"]
                     + part_files,
                     outputs=[gt / "labels" / f"{n}.json" for n in names],
                     params={"capture": capture_digest, "config": config_dict(cfg["labels"]), "code": code["gt"]},
                     root=root)

    def eval_stage():
        import safag

        ckpt = Path(checkpoint) if checkpoint else Path(safag.DEFAULT_CHECKPOINT)
        label_files = sorted((gt / "labels").glob("*.json"))
        return Stage("eval", root / "eval" / ".stamp-eval.json",
                     lambda: evaluation.run(root, cfg["eval"], checkpoint=checkpoint, predictions=predictions,
                                            model=True, progress=progress),
                     inputs=label_files + sorted((gt / "parts").glob("*.json")) + [gt / "review.json", ckpt]
                     + list(predictions),
                     outputs=[root / "eval" / n for n in ("scores.json", "report.html", "predictions.json", "predictions_network.json")],
                     params={"capture": capture_digest, "checkpoint": portable(ckpt, root), "config": config_dict(cfg["eval"]),
                             "code": code["eval"]},
                     root=root)

    return stages + [labels_stage, eval_stage]


def run(session_dir, reference: Path, parts: list[PartSpec], picks: Path | None = None, checkpoint: Path | None = None,
        configs: dict | None = None, force: bool = False, progress=None, on_start=None,
        skip_eval: bool = False, groups: tuple = GROUPS, predictions: tuple = ()) -> list[dict]:
    """Bring the session's outputs up to date: the stages of ``groups`` (GROUPS; all but eval with
    ``skip_eval``), each assuming the groups before it current. Returns per stage {"name", "ran",
    "time_s", "result"}."""
    if not parts:
        raise ToolkitError("give at least one --part NAME:CLASS[:key=value...]")
    if not Path(reference).is_file():
        raise ToolkitError(f"{reference}: reference mesh not found")
    if picks is not None and not Path(picks).is_file():
        raise ToolkitError(f"{picks}: picks file not found")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ToolkitError(f"{checkpoint}: checkpoint not found (leave --checkpoint out for the bundled model)")
    for f in predictions:
        if not Path(f).is_file():
            raise ToolkitError(f"{f}: predictions file not found")
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        raise ToolkitError(f"--part names must differ, got {names}")
    if set(groups) - set(GROUPS):
        raise ValueError(f"groups must be among {GROUPS}, got {groups}")
    wanted = set(groups) - ({"eval"} if skip_eval else set())
    with session_lock(session_dir):  # one writer for the whole chain, not stage by stage
        stages = build_stages(Path(session_dir), Path(reference), parts, picks, checkpoint, configs, progress,
                              tuple(Path(f) for f in predictions))
        last = len(stages) - 1
        chosen = [st for i, st in enumerate(stages)
                  if ("recon" if i == 0 else "eval" if i == last else "gt") in wanted]
        return run_stages(chosen, force=force, on_start=on_start)
