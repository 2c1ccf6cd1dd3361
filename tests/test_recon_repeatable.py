"""recon and gt object repeat bit for bit on identical copies of a session (docs/recon.md,
Repeatability; core/repeatable.py).

Open3D's multi-threaded (TBB) results vary with thread scheduling: ICP sums, parallel RANSAC planes,
the TSDF hash map's extraction order. Thresholds downstream turned that into reconstructions
0.2-2 mm apart (default settings). The stages now run Open3D on one thread, where each call repeats
exactly, and sort the TSDF's output, so the tolerance here is zero: any tolerance would admit the
1e-16 differences that grew into millimetres (without the fix this scan's two runs differ by
~1e-15 or more). One run is in this process, the other in a CLI process of its own."""
import json
import shutil

import numpy as np
import open3d as o3d
import pytest

import recon
from core.errors import ToolkitError
from core.repeatable import ENV_THREADS, open3d_parallel, repeatable_open3d, stage_threads
from gt_tools import run_object
from gt_tools.config import ObjectConfig
from recon.fusion import canonical_mesh_order, canonical_point_order
from synth import SynthConfig
from synth import run as synth_run
from conftest import run_cli

FRAMES = 16  # 22.5 deg a frame: tracks with one loop edge (14 frames: a slow global re-localisation)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A quarter-resolution storage-box orbit (tracks with one loop edge; such scans differed by
    0.2-0.5 mm between runs before)."""
    root = tmp_path_factory.mktemp("repeat") / "box"
    synth_run(root, "storage_box", FRAMES, seed=1, cfg=SynthConfig(resolution_scale=0.25))
    return root


def _copy(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("recon", "gt"))
    return dst


def _poses(root) -> np.ndarray:
    frames = json.loads((root / "recon" / "trajectory.json").read_text())["frames"]
    assert all(f["T_wc"] is not None for f in frames)
    return np.array([f["T_wc"] for f in frames])


def test_recon_and_gt_object_repeat_exactly(session, tmp_path, monkeypatch):
    monkeypatch.delenv(ENV_THREADS, raising=False)
    a, b = _copy(session, tmp_path / "a"), _copy(session, tmp_path / "b")
    before = o3d.utility.get_max_threads()
    seen = set()
    recon.run(a, progress=lambda *_: seen.add(o3d.utility.get_max_threads()))
    assert seen == {1}  # Open3D ran on one thread throughout ...
    assert o3d.utility.get_max_threads() == before  # ... and the caller's setting came back
    res = run_cli("recon", b)
    assert res.returncode == 0, res.stdout + res.stderr
    Ta, Tb = _poses(a), _poses(b)
    assert np.array_equal(Ta, Tb), f"max |dT| {np.abs(Ta - Tb).max():.3g}"
    ma, mb = (o3d.io.read_triangle_mesh(str(r / "recon" / "mesh.ply")) for r in (a, b))
    assert np.array_equal(np.asarray(ma.vertices), np.asarray(mb.vertices))
    assert np.array_equal(np.asarray(ma.triangles), np.asarray(mb.triangles))
    # gt object (table RANSAC, FPFH + RANSAC, yaw search, ICP) on the two reconstructions; a cheaper
    # search than the default (fewer frames, reference points and yaws) makes the same Open3D calls
    cfg = ObjectConfig(frame_stride=4, reference_points=10000, yaw_step_deg=90.0)
    Ta, Tb = (np.array(run_object(r, r / "reference" / "object.ply", cfg=cfg)["T_wo"]) for r in (a, b))
    assert np.array_equal(Ta, Tb), f"max |dT_wo| {np.abs(Ta - Tb).max():.3g}"


def test_thread_limit_nests_and_restores(monkeypatch):
    monkeypatch.delenv(ENV_THREADS, raising=False)
    before = o3d.utility.get_max_threads()
    with repeatable_open3d():
        assert o3d.utility.get_max_threads() == 1
        with repeatable_open3d():
            assert o3d.utility.get_max_threads() == 1
        assert o3d.utility.get_max_threads() == 1  # the inner hold does not lift the outer one
        with open3d_parallel():  # for calls whose results do not depend on the threads
            assert o3d.utility.get_max_threads() == before
        assert o3d.utility.get_max_threads() == 1
    assert o3d.utility.get_max_threads() == before
    with open3d_parallel():  # outside a hold: no change
        assert o3d.utility.get_max_threads() == before
    monkeypatch.setenv(ENV_THREADS, "0")
    assert stage_threads() == 0  # Open3D's default: faster on many cores, not repeatable
    monkeypatch.setenv(ENV_THREADS, "two")
    with pytest.raises(ToolkitError, match=ENV_THREADS), repeatable_open3d():
        pass
    assert o3d.utility.get_max_threads() == before


def _oriented_triangles(m) -> np.ndarray:
    """Each triangle's corner positions in winding order, started at its smallest corner, sorted:
    the mesh's oriented faces whatever the vertex and triangle order."""
    T = np.asarray(m.vertices)[np.asarray(m.triangles)]
    first = np.array([np.lexsort(t.T[::-1])[0] for t in T])
    T = np.stack([T[np.arange(len(T)), (first + k) % 3] for k in range(3)], axis=1).reshape(len(T), 9)
    return T[np.lexsort(T.T[::-1])]


def test_canonical_order_of_extracted_geometry():
    """The TSDF's concurrent hash map hands out the same vertices and points in another order every
    run (recon/fusion.py); the canonical order is the same for any order and keeps every face's
    winding."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(0.1, resolution=8)
    mesh.compute_vertex_normals()
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(0).random((len(mesh.vertices), 3)))
    rng = np.random.default_rng(1)

    def shuffled():
        p = rng.permutation(len(mesh.vertices))
        new_index = np.empty_like(p)
        new_index[p] = np.arange(len(p))
        F = new_index[np.asarray(mesh.triangles)][rng.permutation(len(mesh.triangles))]
        F = np.roll(F, int(rng.integers(3)), axis=1)  # another starting corner, same winding
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices)[p]),
                                      o3d.utility.Vector3iVector(F))
        m.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[p])
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[p])
        return m

    a, b = canonical_mesh_order(shuffled()), canonical_mesh_order(shuffled())
    for attr in ("vertices", "vertex_normals", "vertex_colors", "triangles"):
        assert np.array_equal(np.asarray(getattr(a, attr)), np.asarray(getattr(b, attr))), attr
    assert np.array_equal(_oriented_triangles(a), _oriented_triangles(mesh))
    pts = np.asarray(mesh.vertices)
    pa, pb = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[rng.permutation(len(pts))])) for _ in range(2))
    assert np.array_equal(np.asarray(canonical_point_order(pa).points), np.asarray(canonical_point_order(pb).points))
