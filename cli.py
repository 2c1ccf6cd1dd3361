"""gapart-toolkit command line: capture -> recon -> gt -> eval, plus the SAFAG model.

Thin by design: parse, validate paths, call the stage's ``run``, print a short summary.
Heavy imports (Open3D, torch) happen inside the commands so ``--help`` is instant.
Each stage owns one section below, marked by a banner comment.
"""
from __future__ import annotations

import errno
import functools
from pathlib import Path
from typing import List, Optional

import click
import typer
from typer.core import TyperGroup


class _OrderedGroup(TyperGroup):
    """--help lists ``order`` first (the pipeline's order), then any other command as registered:
    Typer lists a group's own commands before its sub-groups, so registration order alone cannot put
    `gt` between `recon-check` and `eval`."""
    order: tuple = ()

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _hide_none_defaults(self)

    def list_commands(self, ctx):
        names = list(self.commands)
        return [n for n in self.order if n in names] + [n for n in names if n not in self.order]


def _hide_none_defaults(group: click.Group) -> None:
    """typer 0.16's rich help prints "[default: None]" for every option and argument without a default
    (click's plain help skips None; typer's rich path does not check, and has no switch for it)."""
    for cmd in group.commands.values():
        if isinstance(cmd, click.Group):
            _hide_none_defaults(cmd)
        for param in cmd.params:
            if param.default is None:
                param.show_default = False


def _ordered(*order: str) -> type:
    return type("OrderedGroup", (_OrderedGroup,), {"order": order})


app = typer.Typer(add_completion=False, no_args_is_help=True,
                  cls=_ordered("capture", "recon", "recon-check", "gt", "eval", "run", "batch", "demo", "model"),
                  help="Real-world ground truth and evaluation for GAPart 6D pose estimation.")
capture_app = typer.Typer(no_args_is_help=True, cls=_ordered("realsense", "bag", "import", "synth"),
                          help="Capture RGB-D sessions (RealSense, .bag, importers, synthetic).")
import_app = typer.Typer(no_args_is_help=True, cls=_ordered(), help="Import other RGB-D layouts as a session.")
gt_app = typer.Typer(no_args_is_help=True, cls=_ordered("pick", "object", "part", "labels", "review", "export"),
                     help="Ground truth: object pose, parts, per-frame labels.")
model_app = typer.Typer(no_args_is_help=True, cls=_ordered("data", "train", "calibrate", "test", "release"),
                        help="The SAFAG pose model: train and test.")
export_app = typer.Typer(no_args_is_help=True, cls=_ordered(),
                         help="Export labelled sessions as a dataset of another format.")
app.add_typer(capture_app, name="capture")
capture_app.add_typer(import_app, name="import")
app.add_typer(gt_app, name="gt")
gt_app.add_typer(export_app, name="export")
app.add_typer(model_app, name="model")


OS_ERROR_FIXES = {
    errno.ENOSPC: "the disk is full: free some space (or write elsewhere) and re-run",
    errno.EDQUOT: "the disk quota is used up: free some space and re-run",
    errno.EFBIG: "the file is larger than this system allows (ulimit -f?): raise the limit or write elsewhere",
    errno.EROFS: "the folder is on a read-only file system: copy the session somewhere writable",
    errno.EACCES: "no permission: make the folder writable (chmod) or copy the session somewhere writable",
    errno.EPERM: "not permitted: make the folder writable or copy the session somewhere writable",
    errno.ENOENT: "no such file or folder: check the path",
    errno.EIO: "check the free space (df) and that the folder is writable, then re-run",
    errno.EISDIR: "a folder is in the way where a file is expected: move it or choose another path",
    errno.ENOTDIR: "a file is in the way where a folder is expected: move it or choose another path",
}


def os_error_line(e: OSError) -> str:
    """One line for an OSError: the path, what happened, and what to do. Nothing was replaced:
    every output is written aside and renamed in only when complete (core/io.py)."""
    where = e.filename or "a file"
    what = e.strerror or str(e)
    fix = OS_ERROR_FIXES.get(e.errno, "check the path and the disk, then re-run")
    return f"{where}: {what} ({fix}; earlier outputs were left as they were)"


def user_errors(fn):
    """Turn a ToolkitError or OSError into one 'error: ...' line and exit code 1; Ctrl-C into 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from core.errors import ToolkitError

        try:
            return fn(*args, **kwargs)
        except ToolkitError as e:
            typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1)
        except OSError as e:
            typer.secho(f"error: {os_error_line(e)}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1)
        except (KeyboardInterrupt, Exception) as e:  # Ctrl-C inside a native import surfaces as ImportError
            if not _caused_by_interrupt(e):
                raise
            typer.secho("interrupted: earlier outputs were left as they were", fg=typer.colors.YELLOW, err=True)
            raise typer.Exit(130)

    return wrapper


def _caused_by_interrupt(e: BaseException) -> bool:
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


WAIT_HELP = "if another process is writing this session, wait for it instead of stopping"


def _wait_for_lock(wait: bool) -> None:
    from core import lock

    lock.WAIT_DEFAULT = wait


def _load_config(stage: str, path: Optional[Path], session: Optional[Path] = None):
    """The settings of ``stage`` (pipeline.settings.STAGE_CONFIGS) from ``path``; a gt stage's scene
    profile defaults to the one recon ran with on ``session`` (recon/trajectory.json)."""
    from pipeline.settings import stage_settings_from_files

    scene = None
    if session is not None:
        from core.formats import Session, recon_scene

        scene = recon_scene(Session.load(session))
    return stage_settings_from_files({stage: path}, recon_scene=scene)[stage]


# ==== capture ==============================================================================
def _capture_outcome(res, out: Path, wanted: int = 0) -> None:
    """Summarise a RealSense/bag capture; Ctrl-C exits 130 and a device failure 1 (session kept)."""
    msg = f"{res.kept} frames in {out} ({res.seen} framesets seen)"
    if res.stopped_by == "interrupted":
        typer.secho(f"interrupted: kept {msg}; the session is valid", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130)
    if res.stopped_by == "device error":
        typer.secho(f"error: the camera stopped ({res.error}); kept {msg}; the session is valid",
                    fg=typer.colors.RED, err=True)
        raise typer.Exit(1)
    if res.kept == 0:
        typer.secho(f"error: no frame kept in {out} (is the recording shorter than --warmup?)", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)
    short = f" (asked for {wanted})" if wanted and res.kept < wanted else ""
    typer.echo(f"captured {msg}{short}")


class _FrameBar:
    """A tqdm bar that appears with the first frame (not before the device is open)."""

    def __init__(self, total: Optional[int]):
        self.total, self.bar = total, None

    def __call__(self, kept: int, stamp_s: float) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="frame", leave=False)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@capture_app.command("realsense")
@user_errors
def capture_realsense(out: Path = typer.Argument(..., help="new session folder"),
                      frames: Optional[int] = typer.Option(None, help="frames to keep [120]"),
                      fps: Optional[float] = typer.Option(None, help="frames kept per second, device clock [4]"),
                      warmup: Optional[int] = typer.Option(None, help="framesets dropped first, auto-exposure [30]"),
                      record_bag: Optional[Path] = typer.Option(None, help="also record the full-rate streams to this .bag"),
                      serial: str = typer.Option("", help="camera serial when several are attached"),
                      overwrite: bool = typer.Option(False, help="replace a session already in OUT"),
                      config: Optional[Path] = typer.Option(None, help="JSON file of RealSenseSettings")):
    """Capture from a live RealSense camera (L515 profile on an L515, 1280x720 on a D400).

    Example: python cli.py capture realsense scans/box --frames 120 --fps 4
    """
    from capture.realsense import RealSenseSettings, run
    from core.config import load_config

    cfg = load_config(RealSenseSettings, config, frames=frames, fps=fps, warmup=warmup, serial=serial or None)
    bar = _FrameBar(cfg.frames)
    try:
        res = run(out, cfg, overwrite=overwrite, on_frame=bar, record_bag=record_bag)
    finally:
        bar.close()
    _capture_outcome(res, out, cfg.frames)


@capture_app.command("bag")
@user_errors
def capture_bag(bag: Path = typer.Argument(..., help="RealSense .bag recording"),
                out: Path = typer.Argument(..., help="new session folder"),
                fps: Optional[float] = typer.Option(None, help="frames kept per second of recording, 0 = all [4]"),
                warmup: Optional[int] = typer.Option(None, help="framesets dropped first [0]"),
                max_frames: Optional[int] = typer.Option(None, help="stop after this many frames, 0 = all [0]"),
                overwrite: bool = typer.Option(False, help="replace a session already in OUT"),
                config: Optional[Path] = typer.Option(None, help="JSON file of BagSettings")):
    """Make a session from a RealSense .bag recording (any device, L515 included).

    Example: python cli.py capture bag box.bag scans/box --fps 4
    """
    from capture.bag import BagSettings, run
    from core.config import load_config

    cfg = load_config(BagSettings, config, fps=fps, warmup=warmup, max_frames=max_frames)
    bar = _FrameBar(cfg.max_frames or None)
    try:
        res = run(bag, out, cfg, overwrite=overwrite, on_frame=bar)
    finally:
        bar.close()
    _capture_outcome(res, out)


@import_app.command("tsdf-fusion")
@user_errors
def import_tsdf_fusion(src: Path = typer.Argument(..., help="folder of frame-XXXXXX.color.png|jpg, .depth.png, .pose.txt"),
                       out: Path = typer.Argument(..., help="new session folder"),
                       overwrite: bool = typer.Option(False, help="replace a session already in OUT")):
    """Import the tsdf-fusion layout (e.g. shared/data/realsense_tote); poses -> ground_truth.T_wc.

    Example: python cli.py capture import tsdf-fusion ../shared/data/realsense_tote scans/tote
    """
    from capture.importers import import_tsdf_fusion as run

    s = run(src, out, overwrite=overwrite, progress=_gt_bar("import"))
    typer.echo(f"imported {len(s)} frames into {out} (poses as ground_truth.T_wc)")
    info = s.data["capture"]
    if info["poses_reorthonormalised"]:
        typer.echo(f"note: {info['poses_reorthonormalised']} of {len(s)} pose rotations were orthonormal only to "
                   f"{info['pose_max_orthonormal_error']:.1e}; projected onto the nearest rotation")
    if info.get("invalid_depth_pixels"):
        typer.echo(f"note: {info['invalid_depth_pixels']} depth pixels in {info['invalid_depth_frames']} frames held "
                   f"{info['settings']['invalid_depth_raw']} (no reading); written as 0")


@import_app.command("tum")
@user_errors
def import_tum(src: Path = typer.Argument(..., help="TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt)"),
               out: Path = typer.Argument(..., help="new session folder"),
               intrinsics: Optional[str] = typer.Option(None, help="fr1|fr2|fr3|ros or 'fx,fy,cx,cy' (default: from the folder name)"),
               max_dt_s: float = typer.Option(0.02, help="largest rgb/depth (and pose) time difference, seconds"),
               overwrite: bool = typer.Option(False, help="replace a session already in OUT")):
    """Import a TUM RGB-D sequence; rgb/depth associated by timestamp, poses -> ground_truth.T_wc.

    Example: python cli.py capture import tum rgbd_dataset_freiburg1_xyz scans/fr1_xyz
    """
    from capture.importers import TumSettings, import_tum as run

    s, report = run(src, out, TumSettings(max_dt_s=max_dt_s, intrinsics=intrinsics or ""), overwrite=overwrite,
                    progress=_gt_bar("import"))
    typer.echo(f"imported {len(s)} frames into {out} ({report})")


@capture_app.command("synth")
@user_errors
def capture_synth(out: Path = typer.Argument(..., help="new session folder"),
                  scene: str = typer.Option("drawer_cabinet", help="drawer_cabinet | storage_box | laptop | bucket | button_panel"),
                  frames: int = typer.Option(120, help="frames in the scan (a 360-degree orbit; in-situ a sweep in front)"),
                  seed: int = typer.Option(0, help="seed of the object's shape, state and placement, the path and the noise"),
                  overwrite: bool = typer.Option(False, help="replace a session already in OUT"),
                  config: Optional[Path] = typer.Option(None, help="JSON file of SynthConfig settings")):
    """Synthetic L515 scan (ray cast) of an articulated object on a table (or, with a --config of
    {"setting": "in-situ"}, a kitchen-sized cabinet on a floor against a wall), with the full truth.

    Example: python cli.py capture synth scans/cab --scene drawer_cabinet --frames 120 --seed 3
    """
    from synth import SCENE_NAMES, SynthConfig, run
    from core.config import load_config
    from core.errors import ToolkitError

    if scene not in SCENE_NAMES:
        raise ToolkitError(f"unknown scene {scene!r}; choose one of: {', '.join(SCENE_NAMES)}")
    from tqdm import tqdm

    cfg = load_config(SynthConfig, config, frames=frames)
    bar = tqdm(total=cfg.frames, unit="frame", leave=False)
    try:
        s = run(out, scene, cfg.frames, seed, cfg, overwrite=overwrite, progress=lambda i, n: bar.update(1))
    finally:
        bar.close()
    parts = s.ground_truth["objects"][0]["parts"]
    typer.echo(f"rendered {len(s)} frames of {scene} (seed {seed}) into {out}: "
               f"{s.depth_camera.width_px}x{s.depth_camera.height_px} depth, {len(parts)} parts: "
               + ", ".join(f"{p['name']} ({p['class']})" for p in parts))



# ==== recon ================================================================================
@app.command("recon")
@user_errors
def recon_cmd(session: Path = typer.Argument(..., help="session folder (from `capture`)"),
              config: Optional[Path] = typer.Option(None, "--config", help="JSON file overriding ReconConfig settings"),
              scene: Optional[str] = typer.Option(None, "--scene", help="settings profile: tabletop (default: an "
                                                  "object on a table, 0.15-1.2 m) or in-situ (no table, 0.5-3 m); "
                                                  "--config values override it"),
              wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Track the camera and fuse a mesh: writes SESSION/recon/trajectory.json and recon/mesh.ply.

    Example: python cli.py recon scans/tote;  python cli.py recon scans/kitchen --scene in-situ
    """
    _wait_for_lock(wait)
    from tqdm import tqdm

    from recon import run
    from recon.config import ReconConfig

    from core.config import load_config

    cfg = load_config(ReconConfig, config, scene=scene)
    bars = {}

    def progress(stage, done, total):
        if stage not in bars:
            bars[stage] = tqdm(total=total, desc=stage, unit="frame", leave=False)
        bars[stage].update(done - bars[stage].n)

    try:
        s = run(session, cfg, progress)
    finally:
        for b in bars.values():
            b.close()
    typer.echo(f"tracked {s['tracked']}/{s['frames']} frames, fused {s['fused']}, {s['keyframes']} keyframes, "
               f"{s['loop_edges']} loop edges, {s['relocalised']} re-localised, {s['degenerate']} degenerate, "
               f"{s.get('refined', 0)} refined against the model")
    typer.echo(f"mesh: {s['mesh_vertices']} vertices -> {s['mesh']}\ntrajectory -> {s['trajectory']}")
    _warn_tracking(s["tracking"])
    flagged = (s.get("pose_check") or {}).get("flagged_frames") or []
    if flagged:
        typer.secho(f"warning: the pose check flagged {_frames(len(flagged))} ({_frame_list(flagged)}): their poses "
                    "disagree with the fused model (reasons in trajectory.json, frames[i].pose_check); `gt labels` "
                    "flags their labels", fg=typer.colors.YELLOW, err=True)


@app.command("recon-check")
@user_errors
def recon_check_cmd(session: Path = typer.Argument(..., help="session folder with recon/ and ground-truth poses"),
                    delta: int = typer.Option(1, "--delta", min=1, help="RPE frame delta (frames)"),
                    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Compare recon's trajectory with the session's ground-truth poses (ATE, RPE): writes
    SESSION/recon/check/ (estimate.tum, groundtruth.tum, check.json).

    Example: python cli.py recon-check scans/tote --delta 5
    """
    _wait_for_lock(wait)
    from recon.check import run

    c = run(session, delta)
    f, a, r = c["frames"], c["ate"], c["rpe"]
    typer.echo(f"compared {f['compared']} of {f['session']} frames ({len(f['dropped'])} dropped by recon, "
               f"{len(f['missing'])} missing from trajectory.json)")
    for what, key in (("dropped by recon", "dropped"), ("missing from trajectory.json", "missing")):
        if f[key]:
            typer.echo(f"{what}: {_frame_list(f[key])}")
    typer.echo(f"ATE (rigid SE(3) alignment, no scale): RMSE {a['rmse_mm']:.2f} mm, mean {a['mean_mm']:.2f}, "
               f"median {a['median_mm']:.2f}, max {a['max_mm']:.2f} mm")
    if r["pairs"]:
        t, q = r["translation"], r["rotation"]
        typer.echo(f"RPE (delta {_frames(r['delta_frames'])}, {r['pairs']} pairs, {r['skipped_pairs']} skipped over lost "
                   f"frames): translation RMSE {t['rmse_mm']:.2f} mm, mean {t['mean_mm']:.2f}, median "
                   f"{t['median_mm']:.2f}, max {t['max_mm']:.2f} mm; rotation RMSE {q['rmse_deg']:.3f} deg, mean "
                   f"{q['mean_deg']:.3f}, median {q['median_deg']:.3f}, max {q['max_deg']:.3f} deg")
    else:
        typer.echo(f"RPE (delta {_frames(r['delta_frames'])}): no pair of frames both with poses "
                   f"({r['skipped_pairs']} skipped over lost frames)")
    st = c["settings"]
    typer.echo("TUM time stamps: " + ("session.json frames' stamp_s" if st["stamps_note"] is None
                                      else f"frame index ({st['stamps_note']})"))
    typer.echo(f"-> {c['out']} (estimate.tum, groundtruth.tum, check.json)")


def _frames(n: int) -> str:
    return f"{n} frame" if n == 1 else f"{n} frames"


def _frame_list(indices: list, most: int = 12) -> str:
    shown = ", ".join(str(i) for i in indices[:most])
    return shown + (f" ... ({len(indices)} in all)" if len(indices) > most else "")


def _warn_tracking(t: dict) -> None:
    """Name the frames tracking lost; a loud warning when recon judged the tracking poor."""
    if t["dropped_frames"]:
        typer.echo(f"dropped frames: {_frame_list(t['dropped_frames'])}")
    if t["relocalised_frames"]:
        typer.echo(f"re-localised frames: {_frame_list(t['relocalised_frames'])}")
    for r in t["reasons"]:
        typer.secho(f"warning: tracking is poor: {r}; the trajectory is probably wrong there and `gt labels` "
                    "will flag every frame (check the frame order, or re-capture more slowly)",
                    fg=typer.colors.YELLOW, err=True)


# ==== gt ===================================================================================
def _gt_bar(desc: str):
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, unit="frame", leave=False)


@gt_app.command("object")
@user_errors
def gt_object(session: Path = typer.Argument(..., help="session folder with recon/"),
              reference: Path = typer.Option(..., "--reference", help="reference mesh of the object (its own frame, z up)"),
              picks: Optional[Path] = typer.Option(None, "--picks", help="picks JSON (>= 3 pairs, docs/gt.md)"),
              config: Optional[Path] = typer.Option(None, "--config", help="JSON overrides of ObjectConfig (its scene "
                                                    "profile defaults to recon's)"),
              wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Register the reference mesh in the reconstruction -> gt/object.json (T_wo).

    Example: python cli.py gt object S --reference S/reference/object.ply --picks S/gt/picks.json
    """
    _wait_for_lock(wait)
    from gt_tools import run_object

    out = run_object(session, reference, picks, _load_config("object", config, session), progress=_gt_bar("depth"))
    typer.echo(f"gt/object.json: {out['method']}, fitness {out['fitness']:.3f}, inlier RMSE "
               f"{out['inlier_rmse_m'] * 1000:.2f} mm, {out['time_s']:.1f} s")
    if out["suspect"]:
        for r in out["reasons"]:
            typer.secho(f"warning: registration looks wrong: {r}", fg=typer.colors.YELLOW, err=True)
        typer.secho(f"hint: {out['hint']}", fg=typer.colors.YELLOW, err=True)


@gt_app.command("part")
@user_errors
def gt_part(session: Path = typer.Argument(..., help="session folder"),
            name: Optional[str] = typer.Option(None, "--name", help="part name (file name of gt/parts/NAME.json)"),
            cls: Optional[str] = typer.Option(None, "--class", help="GAPart class, e.g. slider_drawer"),
            gapartnet_annotation: Optional[Path] = typer.Option(None, "--gapartnet-annotation",
                                                                help="link_annotation_gapartnet.json"),
            link: Optional[str] = typer.Option(None, "--link", help="link_name in the annotation"),
            mesh: Optional[Path] = typer.Option(None, "--mesh", help="pre-scanned part mesh"),
            picks: Optional[Path] = typer.Option(None, "--picks", help="part picks JSON for --mesh"),
            extract: Optional[Path] = typer.Option(None, "--extract", help="extract JSON (docs/gt.md)"),
            hints: Optional[Path] = typer.Option(None, "--hints", help='hints JSON: {"outward": .., "hinge": ..}'),
            config: Optional[Path] = typer.Option(None, "--config", help="JSON overrides of PartConfig"),
            web: bool = typer.Option(False, "--web", help="extract the part in the browser (docs/workbench.md)"),
            host: str = typer.Option("127.0.0.1", help="--web: address to listen on (127.0.0.1: this machine only)"),
            port: int = typer.Option(8080, help="--web: port of the page"),
            wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Define a part's canonical box in the object frame -> gt/parts/NAME.json.

    Example: python cli.py gt part S --name drawer_0 --class slider_drawer --extract E.json
    (or --web: pick the region in the browser, then save; --name and --class preset the page's fields)
    """
    _wait_for_lock(wait)
    from core.errors import ToolkitError
    from gt_tools import run_part

    if web:
        if any(v is not None for v in (gapartnet_annotation, mesh, picks, extract, hints, config)):
            raise ToolkitError("--web extracts the part in the browser: give only --name, --class, --host, --port")
        from workbench.part import open_part
        from workbench.server import serve, start_server

        server = start_server(host, port)
        try:
            open_part(server, session, name, cls)
        except BaseException:
            server.stop()
            raise
        serve(server, host, port, echo=typer.echo)
        return
    if name is None or cls is None:
        raise ToolkitError("give --name and --class (or --web to extract the part in the browser)")
    if picks is not None and mesh is None:
        raise ToolkitError("--picks goes with --mesh (object picks go to `gt object --picks`)")
    out = run_part(session, name, cls, gapartnet_annotation, link, mesh, picks, extract, hints,
                   _load_config("part", config))
    size_mm = ", ".join(f"{v * 1000:.1f}" for v in out["size_m"])
    typer.echo(f"gt/parts/{name}.json: {out['class']} by {out['method']}, box {size_mm} mm")
    for r in out.get("reasons", []):
        typer.secho(f"warning: {r}", fg=typer.colors.YELLOW, err=True)


@gt_app.command("labels")
@user_errors
def gt_labels(session: Path = typer.Argument(..., help="session folder with gt/object.json and gt/parts/"),
              config: Optional[Path] = typer.Option(None, "--config", help="JSON overrides of LabelConfig (its scene "
                                                    "profile defaults to recon's)"),
              wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Per-frame labels of every part -> gt/labels/, gt/masks/, gt/bop/ (with the depth-residual check).

    Example: python cli.py gt labels S
    """
    _wait_for_lock(wait)
    from gt_tools import run_labels

    out = run_labels(session, _load_config("labels", config, session), progress=_gt_bar("labels"))
    for name, s in out["parts"].items():
        res, rot95, t95 = s["median_depth_residual_mm"], s.get("median_rot_bound95_deg"), s.get("median_trans_bound95_mm")
        bound = "unknown (recon or gt object predate it)" if rot95 is None else f"{rot95:.2f} deg / {t95:.1f} mm"
        typer.echo(f"{name}: visible in {s['visible_frames']}/{s['frames']} frames, median depth residual "
                   f"{'n/a' if res is None else f'{res:.2f} mm'}, median 95 % bound {bound}, "
                   f"{len(s['flagged_frames'])} flagged")
        if s["flagged_frames"]:
            typer.secho(f"warning: {name}: frames {s['flagged_frames'][:10]} are flagged (their reasons are in "
                        f"gt/labels/{name}.json); check gt/object.json (use --picks), the part box and recon's "
                        "pose check", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"{out['frames']} frames in {out['time_s']:.1f} s; BOP export in {session / 'gt' / 'bop'}")
    for r in out.get("tracking_poor", []):
        typer.secho(f"warning: every label is flagged: {r}", fg=typer.colors.YELLOW, err=True)


@export_app.command("bop")
@user_errors
def gt_export_bop(out: Path = typer.Argument(..., help="dataset folder to write (new, empty, or an earlier export)"),
                  sessions: List[Path] = typer.Argument(..., help="labelled session folders, one BOP scene each"),
                  split: str = typer.Option("test", "--split", help="BOP split folder: test, val, train, ..."),
                  wait: bool = typer.Option(False, "--wait", help="if another export writes beside OUT, wait for it")):
    """One BOP dataset of every part of SESSIONs -> OUT/models/, OUT/SPLIT/NNNNNN/ (docs/bop.md).

    Example: python cli.py gt export bop bop_out scans/a scans/b --split test
    """
    _wait_for_lock(wait)
    from gt_tools.export import export_bop

    res = export_bop(out, sessions, split, progress=_gt_bar("bop"))
    for sc in res["scenes"]:
        typer.echo(f"scene {sc['scene_id']:06d} <- {sc['session']}: {sc['images']} images, {sc['instances']} "
                   f"instances, {sc['flagged_images']} images with a flagged label")
    typer.echo(f"{out}: {len(res['scenes'])} scenes, {res['objects']} objects in {res['split']}/ "
               f"({res['time_s']:.1f} s)")
    if res["box_models"]:
        typer.secho(f"note: objects {', '.join(res['box_models'])} have no mesh of their own: their models are their "
                    "boxes (dataset_info.json)", fg=typer.colors.YELLOW, err=True)


@gt_app.command("review")
@user_errors
def gt_review(session: Path = typer.Argument(..., help="session folder with gt/labels"),
              host: str = typer.Option("127.0.0.1", help="address to listen on (127.0.0.1: this machine only)"),
              port: int = typer.Option(8080, help="port of the page")):
    """Step through the labelled frames in the browser; accept or reject each (saved to gt/review.json).

    Example: python cli.py gt review S --port 8080, then open http://127.0.0.1:8080
    """
    from workbench.review import open_review
    from workbench.server import serve, start_server

    server = start_server(host, port)
    try:
        page = open_review(server, session)
    except BaseException:
        server.stop()
        raise
    typer.echo(f"{len(page.frames)} frames, {len(page.decisions)} already reviewed ({session / 'gt' / 'review.json'})")
    serve(server, host, port, echo=typer.echo)


@gt_app.command("pick")
@user_errors
def gt_pick(session: Path = typer.Argument(..., help="session folder with recon/mesh.ply"),
            reference: Optional[Path] = typer.Option(None, "--reference", help="reference mesh of the object "
                                                     "(--web: default SESSION/reference/object.ply)"),
            out: Optional[Path] = typer.Option(None, "--out", help="JSON file to write (--web: default "
                                               "SESSION/gt/picks.json, resumed if it exists)"),
            mode: str = typer.Option("picks", "--mode", help="picks: reference <-> recon mesh; part: part mesh <-> reference; extract: points on the reference"),
            part_mesh: Optional[Path] = typer.Option(None, "--part-mesh", help="part mesh for --mode part"),
            web: bool = typer.Option(False, "--web", help="pick in the browser (--mode picks): scan and reference "
                                     "side by side, each pair saved at once, the alignment shown live"),
            host: str = typer.Option("127.0.0.1", help="--web: address to listen on (127.0.0.1: this machine only)"),
            port: int = typer.Option(8080, help="--web: port of the page")):
    """Pick points in Open3D's editing viewer (shift+click, Q to finish) -> a picks or extract JSON.

    With --web: in the browser instead (docs/workbench.md), on any machine.

    Example: python cli.py gt pick S --web, then open http://127.0.0.1:8080
    """
    from core.errors import ToolkitError
    from core.io import write_json_atomic
    from gt_tools import pick

    if mode not in ("picks", "part", "extract"):
        raise ToolkitError(f"--mode must be picks, part or extract, got {mode!r}")
    if web:
        if mode != "picks":
            raise ToolkitError(f"--web supports --mode picks only, not yet {mode}: drop --web for the Open3D window")
        from workbench.pick import open_pick
        from workbench.server import serve, start_server

        server = start_server(host, port)
        try:
            page = open_pick(server, session, reference, out)
        except BaseException:
            server.stop()
            raise
        typer.echo(f"{len(page.pairs)} pair(s) already in {page.out}" if page.pairs else f"picks go to {page.out}")
        serve(server, host, port, echo=typer.echo)
        return
    if reference is None or out is None:
        raise ToolkitError("give --reference MESH and --out FILE.json (only --web has defaults for them)")
    if mode == "part" and part_mesh is None:
        raise ToolkitError("--mode part needs --part-mesh PART_MESH")
    if not pick.has_display():
        raise ToolkitError(f"no display (DISPLAY is not set): cannot open the picking viewer; {pick.FORMATS_HELP}")
    if mode == "part":
        part_pts = pick.pick_points(part_mesh, "part mesh: shift+click points, Q when done")
        ref_pts = pick.pick_points(reference, "reference mesh: the same points, same order")
        doc = pick.picks_from_points(part_pts, ref_pts, scene_key="object")
        write_json_atomic(out, doc)
        typer.echo(f"{out}: {len(part_pts)} part picks")
        return
    ref_pts = pick.pick_points(reference, "reference mesh: shift+click points, Q when done")
    if mode == "extract":
        doc = {"points": ref_pts.tolist(), "margin_m": 0.005}
    else:
        scene_pts = pick.pick_points(session / "recon" / "mesh.ply", "reconstruction: the same points, same order")
        doc = pick.picks_from_points(ref_pts, scene_pts)
    write_json_atomic(out, doc)
    typer.echo(f"{out}: {len(ref_pts)} points")



# ==== model ================================================================================

@model_app.command("train")
@user_errors
def model_train(out: Path = typer.Option(..., help="Run folder (config, checkpoints, log)."),
                data: Path = typer.Option(Path("runs/safag_data/train.npz"), help="Training set (.npz, `model data`)."),
                config: Optional[Path] = typer.Option(None, help="JSON {\"model\": {...}, \"train\": {...}} overrides."),
                steps: Optional[int] = typer.Option(None, help="Training steps (default: the config's; with --resume, the run's own)."),
                device: str = typer.Option("cpu", help="cpu or cuda."),
                resume: bool = typer.Option(False, help="Continue the run in --out from its last checkpoint."),
                time_limit_min: Optional[float] = typer.Option(None, help="Stop (and save) after this many minutes."),
                init: Optional[Path] = typer.Option(None, help="Start from this checkpoint's weights (fine-tuning; same model settings).")):
    """Train SAFAG (progress bar, periodic checkpoints, resumable; config saved beside the weights).
    Runs under torchrun too: several processes, GPUs or nodes share each batch (docs/model.md).

    Example: python cli.py model train --out runs/safag_v2 --steps 20000 (add --resume to continue it)
    """
    from tqdm import tqdm

    from safag import train

    cfg, tcfg = train.load_recipe(config, steps=steps)
    main = train.is_main_process()  # under torchrun only rank 0 shows the bar and prints
    bar = tqdm(total=tcfg.steps, desc="train", unit="step", disable=not main)

    def progress(step, total, parts):
        bar.total, bar.n = total, step  # a resumed run's total is its own
        bar.set_postfix(loss=f"{parts['loss']:.3f}", rot=f"{parts['rot']:.3f}", refresh=False)
        bar.refresh()

    try:
        # a resumed run keeps its own settings and planned steps unless --steps changes them
        res = train.run(out, data, cfg, None if resume and steps is None else tcfg, device=device, resume=resume, progress=progress,
                        time_limit_s=None if time_limit_min is None else 60 * time_limit_min, init=init)
    finally:
        bar.close()
    if main:
        typer.echo(f"{res['steps']} steps in {res['time_s'] / 60:.1f} min; weights: {res['checkpoint']}")



@model_app.command("data")
@user_errors
def model_data(out: Path = typer.Option(Path("runs/safag_data"), help="Folder for the .npz sets."),
               sets: Optional[List[str]] = typer.Option(None, "--set", help="train, val_seen, val_unseen, test_seen, test_unseen, test_seen_oblique, test_unseen_oblique (default all)."),
               per_class: Optional[int] = typer.Option(None, help="Override samples per class (default: the fixed sets')."),
               seed: Optional[int] = typer.Option(None, help="Override the sets' seed."),
               max_view_deg: Optional[float] = typer.Option(None, help="Override the view range's upper end (deg off the part's outward axis)."),
               min_view_deg: Optional[float] = typer.Option(None, help="Override the view range's lower end."),
               n_points: int = typer.Option(1024, help="Points stored per sample."),
               workers: int = typer.Option(1, help="Processes rendering side by side (the sets are the same whatever the count).")):
    """Render the synthetic SAFAG training, validation and test sets (fixed seeds) into .npz caches.

    Example: python cli.py model data --set test_unseen
    """
    from dataclasses import replace

    from tqdm import tqdm

    from core.gapart import CLASS_NAMES
    from safag.data import SETS, generate, save_npz

    for name in sets or list(SETS):
        if name not in SETS:
            from core.errors import ToolkitError
            raise ToolkitError(f"unknown set {name!r}; choose from {', '.join(SETS)}")
        overrides = {k: v for k, v in (("per_class", per_class), ("seed", seed), ("max_view_deg", max_view_deg),
                                       ("min_view_deg", min_view_deg)) if v is not None}
        spec = replace(SETS[name], **overrides)
        classes, cfg = spec.classes or CLASS_NAMES, spec.data_config(n_points)  # a bad range fails here
        with tqdm(total=len(classes) * spec.per_class, desc=name, unit="sample") as bar:
            d = generate(spec.per_class, spec.split, spec.seed, cfg, classes=classes,
                         progress=lambda k, tot: (setattr(bar, "n", k), bar.refresh()), workers=workers)
        save_npz(out / f"{name}.npz", d)
        typer.echo(f"{name}: {len(d['cls'])} samples -> {out / (name + '.npz')}")


@model_app.command("test")
@user_errors
def model_test(checkpoint: Optional[Path] = typer.Option(None, help="Checkpoint (default: the bundled one)."),
               split: str = typer.Option("seen", help="seen or unseen."),
               oblique: bool = typer.Option(False, help="The split's oblique views (65 to 88 deg off the part's outward axis)."),
               data: Optional[Path] = typer.Option(None, help="Test set .npz (default runs/safag_data/test_SPLIT[_oblique].npz)."),
               json_out: Optional[Path] = typer.Option(None, "--json", help="Write the table as JSON here."),
               baseline: bool = typer.Option(True, help="Also score the OBB baseline."),
               threads: int = typer.Option(1, help="torch threads (1 is fastest on a shared 2-core machine).")):
    """Per-class table (both rotation protocols, translation, accuracies), axis error, throughput.

    Example: python cli.py model test --split unseen
    """
    import torch

    from core.io import write_json_atomic
    from safag import evaluate

    torch.set_num_threads(threads)
    res = evaluate.run(checkpoint, data, split, baseline=baseline, oblique=oblique)
    for key, name in evaluate.METHODS.items():
        typer.echo(evaluate.format_table(res[key], f"{name}, {res['data']}") + "\n")
    if baseline:
        typer.echo(evaluate.format_table(res["obb_baseline"], "OBB baseline, same samples"))
    tp = res["throughput"]
    typer.echo("\nthroughput: " + ", ".join(f"{k.replace('_', ' ')}: {v['samples_per_s']:.1f} samples/s" for k, v in tp.items()))
    if json_out:  # per method exactly its table: one row per class, plus "mean"
        write_json_atomic(json_out, {key: {**res[key]["per_class"], "mean": res[key]["mean"]} for key in evaluate.METHODS})
        typer.echo(f"wrote {json_out}")


@model_app.command("calibrate")
@user_errors
def model_calibrate(checkpoint: Path = typer.Option(..., help="A trained checkpoint (rewritten in place unless --out)."),
                    data: Path = typer.Option(Path("runs/safag_data/train.npz"), help="Its training set (.npz)."),
                    probe_data: Optional[Path] = typer.Option(None, help="Extra doors for the probe (default: probe_doors.npz beside --data, if there)."),
                    out: Optional[Path] = typer.Option(None, help="Write the calibrated checkpoint here instead.")):
    """Give a checkpoint the refiner's default settings and fit its hinge-side probe (safag/refine)
    on the training set's doors and the probe set's; `train` does this itself.

    Example: python cli.py model calibrate --checkpoint runs/safag_v2/safag.pt
    """
    from safag import train

    probe = train.calibrate(checkpoint, data, out, probe_data)
    typer.echo(f"hinge probe fitted on {probe['n_train']} samples -> {out or checkpoint}")


@model_app.command("release")
@user_errors
def model_release(run: Path = typer.Option(..., help="A finished `model train` run folder."),
                  command: str = typer.Option("", help="The training command, for the model card."),
                  threads: int = typer.Option(1, help="torch threads (more only on a machine nothing else runs on).")):
    """Bundle a run as the default checkpoint and write its model card (measured test tables).

    Example: python cli.py model release --run runs/safag_v2 --command "python cli.py model train --out runs/safag_v2"
    """
    import torch

    from safag import release

    torch.set_num_threads(threads)  # see `model test --threads`
    card = release.run(run, command=command)
    s, u = card["tables"]["seen"]["network"]["mean"], card["tables"]["unseen"]["network"]["mean"]
    typer.echo(f"bundled {card['size_mb']:.1f} MB; mean rot err seen {s['rot_err_deg']:.2f} deg, unseen {u['rot_err_deg']:.2f} deg")


# ==== eval, run, demo ======================================================================
def _tqdm_progress(iterable, desc: str, total: int):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False, disable=total < 2)


def _print_scores(scores: dict) -> None:
    seg = scores.get("segmentation")
    if seg:  # an oracle segmentation flatters every method: say so before any number
        typer.echo(f"segmentation: {seg}" + ("; the scores measure pose estimation alone, not detection"
                                             if seg.startswith("oracle") else ""))
    methods = scores.get("methods", [])
    if len(methods) > 1:
        w = max(len(m["name"]) for m in methods)
        typer.echo(f"{'method':<{w}} {'Re deg':>9} {'Te cm':>9} {'10d10cm':>8}   (each the mean over classes)")
        for m in methods:
            c = m["summary"]["mean_over_classes"]
            if "rot_err_deg" in c:
                typer.echo(f"{m['name']:<{w}} {c['rot_err_deg']:>9.2f} {c['trans_err_cm']:>9.2f} {100 * c['acc_10deg10cm']:>8.1f}")
    s = scores["summary"]
    typer.echo(f"{scores['method']}: {s['overall'].get('n', 0)} part-frames scored, "
               f"{s['overall'].get('n_missing', 0)} without a prediction (counted as misses; "
               f"{len(scores['skipped'])} of them had too few segmented points)")
    # a class row pools that class's part-frames; the mean weighs every class alike (the paper's figure);
    # the last row pools every part-frame, so the class with the most frames weighs most
    rows = [(name, c) for name, c in list(s["per_class"].items()) + [("mean over classes", s["mean_over_classes"]),
                                                                    ("all part-frames pooled", s["overall"])]
            if "rot_err_deg" in c]
    acc = {"acc_5deg2cm": "5d2cm", "acc_5deg5cm": "5d5cm", "acc_10deg5cm": "10d5cm", "acc_10deg10cm": "10d10cm"}
    # cells are joined by a space, so a value wider than its column (a 70000.00 cm error) shifts, never merges
    w_name = max([20] + [len(str(name)) for name, _ in rows])
    typer.echo(" ".join([f"{'class':<{w_name}}", f"{'n':>5}", f"{'Re deg':>9}", f"{'Te cm':>9}"]
                        + [f"{h:>7}" for h in acc.values()]))
    for name, c in rows:
        typer.echo(" ".join([f"{name:<{w_name}}", f"{c.get('n', ''):>5}", f"{c['rot_err_deg']:>9.2f}",
                             f"{c['trans_err_cm']:>9.2f}"] + [f"{100 * c[k]:>7.1f}" for k in acc]))


@app.command("eval")
@user_errors
def eval_cmd(session: Path = typer.Argument(..., help="Session folder with gt/labels/"),
             checkpoint: Optional[Path] = typer.Option(None, help="SAFAG checkpoint (default: the bundled one)"),
             predictions: Optional[list[Path]] = typer.Option(None, help="Score this predictions JSON (docs/eval.md); repeat for several methods"),
             model: Optional[bool] = typer.Option(None, "--model/--no-model", help="Score the box-fit baseline, SAFAG and SAFAG + refiner too (default: only without --predictions)"),
             out: Optional[Path] = typer.Option(None, help="Output folder (default: SESSION/eval)"),
             config: Optional[Path] = typer.Option(None, help="JSON overriding EvalConfig settings"),
             refine_config: Optional[Path] = typer.Option(None, help="JSON overriding the checkpoint's refiner settings (RefineConfig, docs/model.md)"),
             wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """Score named methods side by side against the labels: the box-fit baseline (rules), SAFAG and
    SAFAG + refiner on the oracle segmentation, and/or --predictions files; write scores.json and report.html.

    Example: python cli.py eval S --predictions mine.json --model
    """
    _wait_for_lock(wait)
    import eval as evaluation

    cfg = _load_config("eval", config)
    scores = evaluation.run(session, cfg, checkpoint=checkpoint, predictions=predictions or (), model=model,
                            out_dir=out, refine_config=refine_config, progress=_tqdm_progress)
    _print_scores(scores)
    typer.echo(f"report: {(out or session / 'eval') / 'report.html'}")


def _print_stage_table(stages: list) -> None:
    typer.echo(f"{'stage':<28}{'time':>9}")
    for r in stages:
        took = f"{r['time_s']:.1f} s" if r["ran"] else "current"
        typer.echo(f"{r['name']:<28}{took:>9}")


@app.command("run")
@user_errors
def run_cmd(session: Path = typer.Argument(..., help="Session folder (captured)"),
            reference: Path = typer.Option(..., help="Reference mesh of the object (its own frame)"),
            part: List[str] = typer.Option(..., help="NAME:CLASS[:annotation=F:link=L | :mesh=M[:picks=P] | :extract=E]; repeat per part"),
            picks: Optional[Path] = typer.Option(None, help="Point picks for `gt object`"),
            checkpoint: Optional[Path] = typer.Option(None, help="SAFAG checkpoint (default: the bundled one)"),
            force: bool = typer.Option(False, help="Redo every stage even if its outputs are current"),
            recon_config: Optional[Path] = typer.Option(None, help="JSON of ReconConfig settings"),
            object_config: Optional[Path] = typer.Option(None, help="JSON of gt ObjectConfig settings"),
            part_config: Optional[Path] = typer.Option(None, help="JSON of gt PartConfig settings"),
            labels_config: Optional[Path] = typer.Option(None, help="JSON of gt LabelConfig settings"),
            eval_config: Optional[Path] = typer.Option(None, help="JSON of EvalConfig settings"),
            scene: Optional[str] = typer.Option(None, "--scene", help="settings profile of recon, gt object and gt "
                                                "labels: tabletop (default) or in-situ (no table, 0.5-3 m)"),
            wait: bool = typer.Option(False, "--wait", help=WAIT_HELP)):
    """recon, gt object, gt part(s), gt labels and eval in one go, skipping stages whose outputs are current.

    Example: python cli.py run S --reference S/reference/object.ply --part drawer_0:slider_drawer --part handle_0:line_fixed_handle
    """
    _wait_for_lock(wait)
    from pipeline import run as pipeline
    from pipeline.settings import stage_settings_from_files

    specs = [pipeline.parse_part(p, session) for p in part]
    files = {"recon": recon_config, "object": object_config, "part": part_config, "labels": labels_config,
             "eval": eval_config}
    configs = stage_settings_from_files(files, scene=scene)
    stages = pipeline.run(session, reference, specs, picks=picks, checkpoint=checkpoint, configs=configs, force=force,
                          progress=_tqdm_progress, on_start=lambda name: typer.echo(f"-> {name}"))
    _print_stage_table(stages)
    from core.io import read_json

    _print_scores(read_json(session / "eval" / "scores.json", "scores"))
    typer.echo(f"report: {session / 'eval' / 'report.html'}")


@app.command("demo")
@user_errors
def demo_cmd(out: Path = typer.Argument(Path("demo_out"), help="Folder for the demo session"),
             scene: str = typer.Option("drawer_cabinet", help="Synthetic scene"),
             frames: int = typer.Option(120, help="Frames to capture"),
             seed: int = typer.Option(0, help="Scene and camera-path seed"),
             scale: float = typer.Option(0.5, help="Render the cameras at this fraction of the L515's resolution (1: full)"),
             checkpoint: Optional[Path] = typer.Option(None, help="SAFAG checkpoint (default: the bundled one)"),
             force: bool = typer.Option(False, help="Redo every stage")):
    """The embedded default: a synthetic capture, then `run`, then the report (with errors against the truth).

    Example: python cli.py demo demo_out --frames 60
    """
    from pipeline.demo import run_demo

    res = run_demo(out, scene=scene, frames=frames, seed=seed, scale=scale, checkpoint=checkpoint, force=force,
                   progress=_tqdm_progress,
                   on_start=lambda name: typer.echo(f"-> {name}"))
    _print_stage_table(res["stages"])
    typer.echo(f"{'total':<28}{res['total_s']:>7.1f} s")
    le = res["label_errors"]
    if le:
        typer.echo("labels against the synthetic truth (the labelling pipeline's own error):")
        for name, p in le["per_part"].items():
            if p.get("n"):
                typer.echo(f"  {name:<24} {p['class']:<20} {p['n']:>4} frames  rot {p['rot_err_deg']:.2f} deg "
                           f"(median {p['rot_err_median_deg']:.2f})  trans {10 * p['trans_err_cm']:.1f} mm "
                           f"(median {10 * p['trans_err_median_cm']:.1f})")
    _print_scores(res["scores"])
    vt = res["scores_vs_truth"]
    if vt and vt["overall"].get("n"):
        o, ol = vt["overall"], res["scores"]["summary"]["overall"]
        typer.echo(f"the same predictions against the true poses: 10deg10cm {100 * o['acc_10deg10cm']:.1f}% "
                   f"(against the labels {100 * ol['acc_10deg10cm']:.1f}%)")
    typer.echo(f"report: {res['report']}")


@app.command("batch")
@user_errors
def batch_cmd(manifest: Path = typer.Argument(..., help="Sessions to run: a JSON, YAML or CSV manifest (docs/batch.md)"),
              out: Optional[Path] = typer.Option(None, help="Folder for summary.json and summary.html "
                                                 "(default: MANIFEST's folder / MANIFEST-NAME.batch)"),
              workers: Optional[int] = typer.Option(None, help="Local worker processes (default: one per core)"),
              scheduler: Optional[str] = typer.Option(None, help="Send the work to this running Dask scheduler, "
                                                      "e.g. tcp://HOST:8786, instead of a local cluster"),
              memory_limit: str = typer.Option("auto", help="Memory limit per local worker, e.g. 4GB (auto: the "
                                               "machine's memory shared out)"),
              force: bool = typer.Option(False, help="Redo every stage of every session")):
    """recon -> gt -> eval for every session of a manifest, on a Dask cluster; skips current stages.

    Example: python cli.py batch scans/manifest.yaml --workers 2
    """
    from core.errors import ToolkitError
    from pipeline.batch import run_batch
    from pipeline.manifest import load_manifest

    items = load_manifest(manifest)
    if scheduler and workers:
        raise ToolkitError("--workers sizes a local cluster; a --scheduler's cluster has its own workers")
    out = out or manifest.parent / f"{manifest.stem}.batch"
    summary = run_batch(items, out, scheduler=scheduler, n_workers=workers, memory_limit=memory_limit, force=force,
                        progress=_tqdm_progress)
    typer.echo(f"{summary['n_sessions'] - summary['n_failed']} of {summary['n_sessions']} sessions done in "
               f"{summary['wall_s']:.0f} s on {summary['cluster']['workers']} worker(s); stages run: {summary['ran_stages']}")
    for name, m in summary["methods"].items():
        mo = m["mean_over_classes"]
        if "rot_err_deg" in mo:
            typer.echo(f"  {name}: mean over classes {mo['rot_err_deg']:.2f} deg, 10deg10cm "
                       f"{100 * mo['acc_10deg10cm']:.1f} % (pooled over {len(m['sessions'])} sessions)")
    typer.echo(f"summary: {out / 'summary.html'}")
    if summary["failed"]:
        for f in summary["failed"]:
            typer.echo(f"FAILED {f['name']} ({f['stage']}): {f['error']}", err=True)
        raise typer.Exit(1)


if __name__ == "__main__":
    app()
