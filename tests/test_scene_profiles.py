"""Scene profiles (recon --scene tabletop|in-situ; docs/recon.md, Scene profiles): how settings resolve
(profile < config file < command line), the gt stages following recon's profile, and gt object on
an in-situ scene (a cabinet on a floor against a wall, no table) with known truth, with and without
picks, where the tabletop settings fail."""
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import cli
from core.config import load_config
from core.errors import ToolkitError
from core.formats import Session, recon_scene
from core.io import write_json_atomic
from core.se3 import transform_points
from gt_tools import localize
from gt_tools.config import ObjectConfig
from pipeline.manifest import _configs
from pipeline.settings import stage_settings
from recon.config import SCENE_PROFILES, ReconConfig

sys.path.insert(0, str(Path(__file__).parent))
from gt_fixture import make_session, recon_T_wo, simulated_picks  # noqa: E402

runner = CliRunner()


def test_profile_then_file_then_command_line(tmp_path):
    tab, situ = ReconConfig(), load_config(ReconConfig, None, scene="in-situ")
    assert tab.scene == "tabletop" and tab.depth_max_m == 1.2 and tab.plane_removal  # the paper's values
    for k, v in SCENE_PROFILES["in-situ"].items():
        assert getattr(situ, k) == v, k
    assert "loop_max_angle_deg" not in SCENE_PROFILES["in-situ"]
    assert situ.loop_max_angle_deg == tab.loop_max_angle_deg  # a field the profile leaves alone keeps its default
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"scene": "in-situ", "depth_max_m": 2.5}))
    c = load_config(ReconConfig, f)
    assert c.scene == "in-situ" and c.depth_max_m == 2.5 and c.track_voxel_m == SCENE_PROFILES["in-situ"]["track_voxel_m"]
    c = load_config(ReconConfig, f, scene="tabletop")  # the command line's --scene wins over the file's
    assert c.scene == "tabletop" and c.depth_max_m == 2.5 and c.track_voxel_m == tab.track_voxel_m
    assert ReconConfig.for_scene("in-situ", voxel_size_m=0.02).voxel_size_m == 0.02
    with pytest.raises(ToolkitError, match=r"\[scene\]: expected one of \['in-situ', 'tabletop'\]"):
        load_config(ReconConfig, None, scene="kitchen")


def test_recon_cli_rejects_an_unknown_scene(tmp_path):
    make_session(tmp_path / "s", frames=2, write_recon=False)
    r = runner.invoke(cli.app, ["recon", str(tmp_path / "s"), "--scene", "kitchen"])
    assert r.exit_code == 1 and "expected one of ['in-situ', 'tabletop']" in r.output
    assert not (tmp_path / "s" / "recon").exists()


def test_gt_stages_follow_recon_scene(tmp_path):
    """gt object and gt labels take the profile recon ran with (trajectory.json), unless their own
    config names one; trajectories from before profiles mean tabletop. A batch manifest's gt
    settings follow its recon settings' scene the same way."""
    root = tmp_path / "s"
    make_session(root, frames=2, in_situ=True)
    s = Session.load(root)
    assert recon_scene(s) == "in-situ"
    assert cli._load_config("object", None, root).scene == "in-situ"
    assert cli._load_config("object", None, root).max_height_m == 2.5
    assert cli._load_config("labels", None, root).residual_flag_mm == 8.0
    f = tmp_path / "o.json"
    f.write_text(json.dumps({"scene": "tabletop"}))
    assert cli._load_config("object", f, root).max_height_m == 0.35
    old = tmp_path / "old"
    make_session(old, frames=2)
    assert recon_scene(Session.load(old)) == "tabletop" and cli._load_config("object", None, old).scene == "tabletop"
    got = _configs({"recon": {"scene": "in-situ"}, "object": {"seed": 3}, "labels": {"scene": "tabletop"}}, "m.yaml")
    assert got["object"].scene == "in-situ" and got["object"].seed == 3 and got["labels"].scene == "tabletop"


def test_stage_settings_scene_rule():
    """The one rule every caller uses: --scene sets every profiled stage over its values; otherwise the
    gt stages take recon's scene (its values', else the scene recon ran with), unless they name one."""
    forced = stage_settings({"object": {"scene": "tabletop"}, "labels": {}}, scene="in-situ")
    assert (forced["recon"].scene, forced["object"].scene, forced["labels"].scene) == ("in-situ",) * 3
    assert forced["object"].max_height_m == 2.5  # the profile's value, not tabletop's 0.35
    ran = stage_settings({"labels": {"scene": "tabletop"}}, recon_scene="in-situ", stages=("object", "labels"))
    assert set(ran) == {"object", "labels"} and ran["object"].scene == "in-situ" and ran["labels"].scene == "tabletop"
    own = stage_settings({"recon": {"scene": "tabletop"}}, recon_scene="in-situ")
    assert own["recon"].scene == own["object"].scene == "tabletop"  # recon's values win over what it ran with
    with pytest.raises(ToolkitError, match=r"o\.json \[scene\]"):
        stage_settings({"object": {"scene": "garden"}}, {"object": "o.json"}, stages=("object",))


def test_remove_walls_keeps_the_object():
    """A floor, a 3 m wall and a 0.6 x 0.5 x 0.8 m cabinet against it: the wall goes, the cabinet's
    front (0.6 m wide, parallel to the wall) stays, as does every other cabinet point."""
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-1.5, 1.5, 20000), np.full(20000, 0.5), rng.uniform(0.02, 2.0, 20000)]
    u = rng.uniform(0, 1, (6000, 2))
    front = np.c_[-0.3 + 0.6 * u[:, 0], np.zeros(6000), 0.02 + 0.78 * u[:, 1]]
    side = np.c_[np.full(4000, 0.3), 0.5 * u[:4000, 0], 0.02 + 0.78 * u[:4000, 1]]
    top = np.c_[-0.3 + 0.6 * u[:3000, 0], 0.5 * u[:3000, 1], np.full(3000, 0.8)]
    cabinet = np.vstack([front, side, top])
    kept = localize.remove_walls(np.vstack([wall, cabinet]), np.array([0, 0, 1.0]),
                                 load_config(ObjectConfig, None, scene="in-situ"))
    assert np.all(kept[:, 1] < 0.5 - 0.01)  # nothing of the wall
    # the side's last 15 mm before the wall go with it (plane_dist_m): 3 % of the side
    assert len(kept) > 0.99 * len(cabinet) - 0.03 * len(side)
    assert len(localize.remove_walls(np.vstack([wall, cabinet]), np.array([0, 0, 1.0]), ObjectConfig())) == 33000  # tabletop: none removed


@pytest.fixture(scope="module")
def in_situ_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("insitu") / "s"
    truth = make_session(root, frames=12, in_situ=True)
    write_json_atomic(root / "picks.json", simulated_picks(truth))
    write_json_atomic(root / "tabletop.json", {"scene": "tabletop"})
    return root, truth


def _object_error(root, truth):
    o = json.loads((root / "gt" / "object.json").read_text())
    T, T_true = np.array(o["T_wo"]), recon_T_wo(truth)
    c = np.clip((np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2, -1, 1)
    return o, np.degrees(np.arccos(c)), np.linalg.norm(T[:3, 3] - T_true[:3, 3])


@pytest.mark.parametrize("picks", [True, False])
def test_gt_object_in_situ(in_situ_session, picks):
    """The cabinet against the wall, cameras 1.3-1.8 m away (the fixture's true recon says in-situ):
    with the in-situ profile the picks pose (no support plane: the points near the picks' pose)
    and the automatic one (the floor as support, the wall removed) are within 0.5 deg / 2 mm of
    the truth (1 mm depth noise, 3 mm picks, 8 mm voxels: measured 0.05 deg / 0.3 mm and 0.02 deg /
    0.1 mm) and not suspect. With the tabletop settings the wall is taken for the object: the picks
    pose is flagged and the automatic one is flagged and far off."""
    root, truth = in_situ_session
    args = ["gt", "object", str(root), "--reference", str(root / "reference" / "object.ply")]
    args += ["--picks", str(root / "picks.json")] if picks else []
    r = runner.invoke(cli.app, args)
    assert r.exit_code == 0, r.output
    o, deg, m = _object_error(root, truth)
    assert o["config"]["scene"] == "in-situ" and not o["suspect"], o["reasons"]
    assert deg < 0.5 and m < 0.002
    assert (o["table_plane_w"] is None) == picks
    r = runner.invoke(cli.app, args + ["--config", str(root / "tabletop.json")])
    assert r.exit_code == 0, r.output
    o, deg, m = _object_error(root, truth)
    assert o["config"]["scene"] == "tabletop" and o["suspect"]
    if not picks:
        assert m > 0.1


def test_recon_in_situ_tracks_without_a_table(tmp_path):
    """A synthetic cabinet on a floor against a wall, 1.3-2.3 m away (quarter resolution, 24 frames
    over a 40-degree arc): `recon --scene in-situ` tracks every frame within 10 mm ATE (measured
    3.0 mm; the benchmark's target for in-situ scans) and records the profile; with the tabletop
    profile (1.2 m depth limit, table removal) it cannot start: an error naming the crop, and
    nothing written in recon/."""
    from recon.evaluate import ate
    from synth import SynthConfig
    from synth import run as synth_run

    root = tmp_path / "s"
    synth_run(root, "drawer_cabinet", 24, seed=3, cfg=SynthConfig(setting="in-situ", resolution_scale=0.25, sweep_deg=20.0))
    r = runner.invoke(cli.app, ["recon", str(root)])
    assert r.exit_code == 1 and re.search(r"only \d of 24 frames could be tracked", r.output) and "crop" in r.output
    assert not (root / "recon" / "trajectory.json").exists()
    r = runner.invoke(cli.app, ["recon", str(root), "--scene", "in-situ"])
    assert r.exit_code == 0, r.output
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    assert traj["config"]["scene"] == "in-situ" and traj["config"]["track_voxel_m"] == 0.035
    poses = [None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]]
    assert all(T is not None for T in poses)
    err, _, _ = ate(poses, Session.load(root).gt_T_wc())
    assert err < 0.010
