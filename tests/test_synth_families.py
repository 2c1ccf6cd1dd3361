"""synth: the extra shape families (synth.parts.ALL_FAMILIES, build_scene(..., families=...)).

The default scenes must not change at all (every benchmark and test of the toolkit uses them); the new
families must keep each class's canonical frame, box and symmetry (core/gapart.py)."""
import hashlib

import numpy as np
import pytest
import trimesh

from core.errors import ToolkitError
from core.gapart import AXIS, MIRROR, get_class
from core.se3 import inv_T, transform_points
from gt_tools.register import SurfaceDistance
from synth import parts as P
from synth.parts import ALL_FAMILIES, FAMILIES
from synth.scenes import SCENE_NAMES, build_scene

# sha256 of the default scenes (seeds 0-4) as the generator built them BEFORE the extra families were
# added (computed with the unmodified synth/parts.py and synth/scenes.py): the known truth of the old
# generator, so families=None must reproduce it bit for bit.
OLD_HASHES = {
    "drawer_cabinet:0": "97412f4e99fb5aa0066278764070c22f32fba3afc52a1f4cec39cef2341700ea",
    "drawer_cabinet:1": "e401fb3f1f0b4ed997b8222d62caa7d471c22dadd5a7f41bb19bc3f2a1a20b4a",
    "drawer_cabinet:2": "17d5ca5521e0352b12ae7fcda9961cfcd0cfb640349a93464da11e5e868d2e32",
    "drawer_cabinet:3": "f21f4d85797f293cf1d5ab77121b3d2279c7a9c02e3e623f7165da07fcc06397",
    "drawer_cabinet:4": "819980b89d29459b867aa96aa6dbd146e25c3f91f99e3f45829cbe0f267ce30b",
    "storage_box:0": "ba24c23b285f3bbf8b78169b231f011ee8476a4cbb30316d39ee4158f540366b",
    "storage_box:1": "5b2c34bdf93f58027ea6f68456ce8884623f63ec3d814726d19f9c91a8b18d57",
    "storage_box:2": "44d22847d407c1741e3d7d91ec2e70062bf892f24178a3287d189af6c3d355a6",
    "storage_box:3": "b2d8f6113400a0e0ac03f151e1f87a1d0ca5d8b537a27f77b2c160c737c6c53c",
    "storage_box:4": "d6b40ad8ad6aaea7045032453f5783d2f526fea121788c5c8116cdf9743bdbcf",
    "laptop:0": "1ab367f3c24abc331a1a8a994decec7869ecb2b142aaae1d86ba1bbbcf0ad5bf",
    "laptop:1": "e3edcc002253a0265cb7a6cb3afc1ee1bf7cbe6652f3a11c8b7cb7ef371f9aed",
    "laptop:2": "85511d32b9cd5fd189a8684f1a724d44428b69fe6b577244023d292c62b974cd",
    "laptop:3": "a2c91864325a6181d206e250f8e956d5ffaec77df663d27940ae3a04bd85800b",
    "laptop:4": "c691fa22fedab9821d3317cb9b221574cb1f5738e6e7467ad3b43a360ff48180",
    "bucket:0": "f36e0f0f1b6cfc4dbc8a982e3ce96b862709ddb40bd08643e0f3eab999a197be",
    "bucket:1": "f81af868841cff0c8290e50ceccaf872e100cafc4a56f05d9fb1218c9105ee65",
    "bucket:2": "5f95536c473dd79c34712ae6b413ab90ee5fd5a7e52827d1ef253b2e9f00372c",
    "bucket:3": "8a5184bc1bcffe8c6bafdda0148f22ac7a13550134540dead1452ddfd396447f",
    "bucket:4": "d9eb407039cdbd00b0f8ec372846d17209247c9c608598029e6f1f188dc60ba3",
    "button_panel:0": "714263efa4844c4c9f828645d342f16dc94d392f54ad2ca32ee5c904bc4ebde1",
    "button_panel:1": "d245245958d59b531362fa45502b908b0c12126cb1ed4d4ed5310c49a009555b",
    "button_panel:2": "6abd4c290c788e1cf906a41b9b155fac09a2fcef253fffde168e8500748aa531",
    "button_panel:3": "17727f957eea2b011680a5f52659cb7738bfc56adc3284e4e6ae1f80cd12ffce",
    "button_panel:4": "bb89829f78f0da4874ad4d4362e01be14a8c3b956589ec093e1fed51e1ba41f8",
}
SEEDS = range(40)  # per host: enough for every family of every class to show up at least once


def r9(a) -> np.ndarray:
    """Floats rounded to 1e-9 (+ 0.0 turns -0.0 into 0.0): the last bits of float sums can differ
    between CPUs and numpy builds (SIMD paths), the geometry to 1 nm does not."""
    return np.round(np.asarray(a, float), 9) + 0.0


def scene_hash(scene) -> str:
    d = hashlib.sha256()
    m = scene.object_mesh
    for a in (r9(m.vertices), np.asarray(m.faces, np.int64), np.asarray(scene.face_part, np.int64)):
        d.update(np.ascontiguousarray(a).tobytes())
    for p in scene.parts:
        d.update(r9(p.T_op).tobytes())
        d.update(r9(p.size_m).tobytes())
        d.update(p.family.encode())
    return d.hexdigest()


def in_part_frame(p) -> trimesh.Trimesh:
    m = p.mesh.copy()
    m.apply_transform(inv_T(p.T_op))
    return m


def symmetry_error(m: trimesh.Trimesh, S: np.ndarray) -> np.ndarray:
    """Distances (m) from the mapped surface samples ``S p`` to the surface itself: all ~0 when S maps
    the mesh onto itself. Point to surface, not point to point: two samplings of a 40 cm door with a
    few thousand points lie millimetres apart even where the shapes agree exactly."""
    pts = trimesh.sample.sample_surface(m, 4000, seed=0)[0]
    return SurfaceDistance(m)(pts @ np.asarray(S).T)


def without_part(scene, k) -> trimesh.Trimesh:
    m = scene.object_mesh
    return trimesh.Trimesh(m.vertices, m.faces[scene.face_part != k], process=False)


@pytest.fixture(scope="module")
def all_scenes():
    return [build_scene(n, np.random.default_rng(s), families=ALL_FAMILIES) for n in SCENE_NAMES for s in SEEDS]


@pytest.fixture(scope="module")
def samples(all_scenes):
    """One part of every (class, family): the first one built."""
    out = {}
    for sc in all_scenes:
        for p in sc.parts:
            out.setdefault((p.cls, p.family), p)
    return out


def test_family_tables():
    assert FAMILIES == {"line_fixed_handle": ("u_bar", "box_bar"), "round_fixed_handle": ("mushroom", "cylinder"),
                        "slider_button": ("cylinder", "box"), "hinge_door": ("flat", "framed"),
                        "slider_drawer": ("inset_front", "overlay_front"), "slider_lid": ("flat_disc", "dome"),
                        "hinge_lid": ("flat", "rounded"), "hinge_knob": ("cylinder", "cone"),
                        "hinge_handle": ("arc", "u_bar")}
    assert list(ALL_FAMILIES) == list(FAMILIES)
    for cls, fams in ALL_FAMILIES.items():
        assert len(fams) == 6 == len(set(fams)) and fams[:2] == FAMILIES[cls], cls
    assert set(P.DRAWER_MOUNT) == set(ALL_FAMILIES["slider_drawer"])


def test_default_scenes_are_bit_identical_to_the_old_generator():
    for name in SCENE_NAMES:
        for s in range(5):
            assert scene_hash(build_scene(name, np.random.default_rng(s))) == OLD_HASHES[f"{name}:{s}"], (name, s)
    # naming the default families explicitly is the same thing
    assert scene_hash(build_scene("bucket", np.random.default_rng(3), families=FAMILIES)) == OLD_HASHES["bucket:3"]


def test_every_family_appears(all_scenes):
    seen = {cls: set() for cls in ALL_FAMILIES}
    for sc in all_scenes:
        for p in sc.parts:
            assert p.family in ALL_FAMILIES[p.cls], (p.cls, p.family)
            seen[p.cls].add(p.family)
    for cls, fams in ALL_FAMILIES.items():
        assert seen[cls] == set(fams), (cls, set(fams) - seen[cls])


def test_parts_lie_in_their_boxes_and_meshes_are_closed(all_scenes):
    for sc in all_scenes:
        for p in sc.parts:
            v = transform_points(inv_T(p.T_op), p.mesh.vertices)
            assert np.all(np.abs(v) <= p.size_m / 2 + 1e-6), (sc.name, p.name, p.family)
            np.testing.assert_allclose(v.max(0) - v.min(0), p.size_m, atol=1e-6)  # the box is tight
    for sc in all_scenes[::len(SEEDS) // 4]:  # a few scenes per host: each component closed, normals out
        for c in sc.object_mesh.split(only_watertight=False):
            assert c.is_watertight and c.volume > 0, sc.name


def test_axis_classes_are_round_about_z(samples):
    """New families of the AXIS classes: as wide in x as in y (5 %), centred on z, and a turn about z
    by an angle off the 32-facet grid (0.7 rad) maps the surface onto itself (a knob's pointer ridge
    and grip ribs are what is left: 0.2 mm on average)."""
    c, s = np.cos(0.7), np.sin(0.7)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    for (cls, fam), p in samples.items():
        if get_class(cls).symmetry_type != AXIS or fam in FAMILIES[cls]:
            continue
        m = in_part_frame(p)
        ext = np.ptp(m.vertices, axis=0)
        assert abs(ext[0] / ext[1] - 1) < 0.05, (cls, fam, ext)
        np.testing.assert_allclose(m.vertices[:, :2].max(0), -m.vertices[:, :2].min(0), rtol=0.05)
        d = symmetry_error(m, Rz)
        assert d.mean() < 0.0005, (cls, fam, d.mean())
        if cls != "hinge_knob":
            assert np.percentile(d, 99) < 0.001, (cls, fam)


def test_mirror_classes_map_onto_themselves(samples):
    """Handles (pi turn about z): the class's discrete symmetry itself. Doors and lids (pi turn about
    y, x -> -x and z -> -z): a front differs from its back (so does "framed", and a laptop lid carries
    its screen on the inside), so its in-plane part is checked, the mirror x -> -x, and y -> -y as
    "framed" has. All families, old ones included."""
    for (cls, fam), p in samples.items():
        gc = get_class(cls)
        if gc.symmetry_type != MIRROR:
            continue
        syms = list(gc.discrete_syms[1:])
        if cls in ("hinge_door", "hinge_lid"):
            syms = [np.diag([-1.0, 1, 1]), np.diag([1.0, -1, 1])]
        m = in_part_frame(p)
        for S in syms:
            d = symmetry_error(m, S)
            assert d.mean() < 5e-5 and d.max() < 0.001, (cls, fam, S, d.mean(), d.max())


def test_new_parts_keep_the_scene_conventions(all_scenes):
    """Mounted parts sit on their host (mounting point within 5 mm), hinged panels close flat onto the
    body, drawer fronts are at the cabinet's front, lids rest on the rim (a skirted lid's ring hangs
    down outside it)."""
    for sc in all_scenes[::4]:
        body_v = sc.object_mesh.vertices[np.unique(sc.object_mesh.faces[sc.face_part < 0])]
        for k, p in enumerate(sc.parts):
            sx, sy, sz = p.size_m
            if p.cls in ("line_fixed_handle", "round_fixed_handle", "slider_button", "hinge_knob", "hinge_handle"):
                mount = [[-sx / 2, 0, -sz / 2], [sx / 2, 0, -sz / 2]] if p.cls == "hinge_handle" else [[0, 0, -sz / 2]]
                d = SurfaceDistance(without_part(sc, k))(transform_points(p.T_op, np.array(mount)))
                assert d.max() < 0.005, (sc.name, p.name, p.family, d)
            if p.cls in ("hinge_door", "hinge_lid"):
                n = np.array([1.0, 0, 0]) if p.cls == "hinge_door" else np.array([0, 0, 1.0])
                x, z = p.T_op[:3, 0], p.T_op[:3, 2]
                T_closed = P.hinge_motion(p, -np.arctan2(np.cross(n, z) @ x, z @ n)) @ p.T_op
                body = SurfaceDistance(trimesh.Trimesh(sc.object_mesh.vertices, sc.object_mesh.faces[sc.face_part < 0]))
                inner = [[a * (sx / 2 - 0.004), b * (sy / 2 - 0.004), -sz / 2] for a in (-1, 1) for b in (-1, 1)]
                assert body(transform_points(T_closed, np.array(inner))).max() < 0.002, (sc.name, p.family)
            if p.cls == "slider_drawer":
                assert p.T_op[0, 3] + sx / 2 >= body_v[:, 0].max() - 0.0045, p.family
            if p.cls == "slider_lid":
                v = p.mesh.vertices
                low = v[v[:, 2] < body_v[:, 2].max() - 1e-9]  # only a skirt reaches below the rim's top
                assert p.family == "skirted" or len(low) == 0
                if len(low):
                    near = body_v[body_v[:, 2] > low[:, 2].min()]
                    assert np.linalg.norm(low[:, :2], axis=1).min() > np.linalg.norm(near[:, :2], axis=1).max()


def test_knobs_keep_their_pointer_along_plus_x(samples):
    for fam in ALL_FAMILIES["hinge_knob"]:
        v = in_part_frame(samples[("hinge_knob", fam)]).vertices
        top = v[v[:, 2] > v[:, 2].max() - 1e-6]  # the ridge's top face
        assert top[:, 0].min() > -1e-6 and top[:, 0].max() > 0.005 and np.abs(top[:, 1]).max() < 0.002, fam


def test_a_subset_dict_only_changes_its_classes():
    fams = {"hinge_knob": ("fluted",), "slider_button": ("domed", "ring_cap")}
    for s in range(6):
        sc = build_scene("button_panel", np.random.default_rng(s), families=fams)
        for p in sc.parts:
            assert p.family in fams.get(p.cls, FAMILIES[p.cls])
        laptop = build_scene("laptop", np.random.default_rng(s), families=fams)
        assert {p.family for p in laptop.parts if p.cls == "hinge_lid"} <= set(FAMILIES["hinge_lid"])


def test_unknown_family_or_class_is_a_toolkit_error():
    with pytest.raises(ToolkitError, match=r"'teapot'.*slider_lid|slider_lid.*'teapot'"):
        build_scene("bucket", np.random.default_rng(0), families={"slider_lid": ("dome", "teapot")})
    with pytest.raises(ToolkitError, match="hinge_knob"):
        build_scene("button_panel", np.random.default_rng(0), families={"hinge_knob": ()})
    with pytest.raises(ToolkitError, match="spoon"):
        build_scene("bucket", np.random.default_rng(0), families={"spoon": ("dome",)})
    with pytest.raises(ToolkitError, match=r"'bogus'.*slider_button"):  # the builders check too
        P.button(np.random.default_rng(0), "bogus")
