"""`gt review SESSION`: step through the frames, see each label drawn on the colour image and its
mask on the depth, the depth residual over the session, and accept or reject frames.

Every decision is written to gt/review.json at once (core/formats/review.py), so closing the page
loses nothing; `gt labels` (its gt/bop files), `gt export bop` and eval honour it.
"""
from __future__ import annotations

import numpy as np

from core import formats
from core.errors import ToolkitError
from core.lock import session_lock

LABEL_RGB = (255, 225, 0)  # the label colour of eval/draw.py (BGR (0, 225, 255)), as RGB
MASK_RGB = np.array([0, 160, 255])


def residual_plot(labels: dict, decisions: dict, current: int, width_px: int = 640) -> np.ndarray:
    """(H, W, 3) uint8: each part's depth residual (mm) per frame; flagged frames red, rejected
    ones black crosses, the current frame a grey line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(width_px / 100, 2.2), dpi=100)
    for name, lab in labels.items():
        fr = [f for f in lab["frames"] if f.get("depth_residual_mm") is not None]
        idx = [int(f["index"]) for f in fr]
        ax.plot(idx, [f["depth_residual_mm"] for f in fr], lw=1, label=name)
        bad = [(int(f["index"]), f["depth_residual_mm"]) for f in fr if f.get("flagged")]
        if bad:
            ax.scatter(*zip(*bad), s=12, c="red", zorder=3)
    rejected = [i for i, d in decisions.items() if d["decision"] == "reject"]
    if rejected:
        ax.scatter(rejected, [0] * len(rejected), marker="x", c="black", s=30, zorder=4)
    ax.axvline(current, color="0.5", lw=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("depth residual mm")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def mask_view(session, labels: dict, pos: int, index: int) -> np.ndarray:
    """(H, W, 3) uint8: the depth image (grey) with every part's visible mask tinted."""
    depth = session.read_depth_m(pos)
    valid = depth > 0
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        grey[valid] = (255 * (1 - np.clip((depth[valid] - lo) / max(hi - lo, 1e-6), 0, 1)) * 0.8 + 30).astype(np.uint8)
    img = np.repeat(grey[..., None], 3, axis=2).astype(np.float64)
    for lab_name, lab in labels.items():
        f = next((f for f in lab["frames"] if int(f["index"]) == index and (f.get("visible_px") or 0) > 0), None)
        if f is None:
            continue
        path = formats.mask_path(session, lab_name, f)
        if path.is_file():
            m = formats.read_mask(path, depth.shape)
            img[m] = 0.45 * img[m] + 0.55 * MASK_RGB
    return img.astype(np.uint8)


def colour_view(session, labels: dict, pos: int, index: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the colour image with each visible part's label box and axes."""
    from eval.draw import overlay

    parts = []
    for name, lab in labels.items():
        f = next((f for f in lab["frames"] if int(f["index"]) == index and f.get("T_cp") is not None
                  and (f.get("visible_px") or 0) > 0), None)
        if f is not None:
            parts.append({"name": name, "T_cp_label": np.asarray(f["T_cp"], float), "T_cp_pred": None,
                          "size_m": formats.part_size_m(session, name, lab)})
    bgr = overlay(session.read_color(pos), session.color_camera, session.T_kc, parts)
    return bgr[..., ::-1].copy()


def frame_text(labels: dict, index: int, decision: dict | None) -> str:
    """Markdown: the frame's decision and, per part, its visibility, residual and flags."""
    state = "not reviewed" if decision is None else f"**{decision['decision']}ed**" + (
        f" ({decision['note']})" if decision.get("note") else "")
    lines = [f"### frame {index}: {state}", "", "| part | visible px | residual mm | flag |", "|---|---|---|---|"]
    for name, lab in labels.items():
        f = next((f for f in lab["frames"] if int(f["index"]) == index), None)
        if f is None:
            continue
        res = f.get("depth_residual_mm")
        flag = "; ".join(f.get("reasons") or []) if f.get("flagged") else ("untracked" if not f.get("tracked", True) else "")
        lines.append(f"| {name} | {f.get('visible_px') or 0} | {'-' if res is None else f'{res:.1f}'} | {flag} |")
    return "\n".join(lines)


class ReviewPage:
    """The review page's state: the session, its labels (as written, without the review), the
    decisions so far and the frame shown."""

    def __init__(self, server, session_dir):
        self.server = server
        self.session = formats.Session.load(session_dir)
        self.labels = formats.load_labels(self.session, review=False)
        self.decisions = formats.load_review(self.session)
        self.pos = formats.frame_positions(self.session)
        self.frames = sorted({int(f["index"]) for lab in self.labels.values() for f in lab["frames"]
                              if f.get("T_cp") is not None and int(f["index"]) in self.pos})
        try:
            self.traj = formats.load_trajectory(self.session)
        except ToolkitError:  # labels without a reconstruction (imported ones): no camera in the 3D view
            self.traj = {}
        self.current = 0
        self._build()
        self.show(0)

    def _build(self) -> None:
        gui, scene = self.server.gui, self.server.scene
        gui.add_markdown(f"**Review** `{self.session.root.name}`: {len(self.frames)} frames, "
                         f"{len(self.labels)} parts. Yellow: the label's box and axes; blue: its mask.")
        self.slider = gui.add_slider("frame", min=0, max=max(len(self.frames) - 1, 0), step=1, initial_value=0)
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))
        prev_btn, next_btn = gui.add_button("Previous"), gui.add_button("Next")
        prev_btn.on_click(lambda _: self.step(-1))
        next_btn.on_click(lambda _: self.step(+1))
        self.note = gui.add_text("note", initial_value="")
        for label, decision in (("Accept", "accept"), ("Reject", "reject"), ("Clear", None)):
            gui.add_button(label).on_click(lambda _, d=decision: self.decide(d))
        next_flag = gui.add_button("Next flagged")
        next_flag.on_click(lambda _: self.next_flagged())
        self.info = gui.add_markdown("")
        self.colour = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="colour", format="jpeg")
        self.mask = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="mask", format="jpeg")
        self.plot = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="depth residual", format="png")
        mesh_path = self.session.recon_dir / "mesh.ply"
        if mesh_path.is_file():
            mesh = formats.load_mesh(mesh_path, "reconstructed mesh")
            scene.add_mesh_simple("/scan", np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32),
                                  color=(180, 180, 180))
        self.frustum = None

    def step(self, delta: int) -> None:
        self.show(min(max(self.current + delta, 0), len(self.frames) - 1))

    def next_flagged(self) -> None:
        """The next frame (after the current one) where a label is flagged and no decision is made."""
        for k in range(self.current + 1, len(self.frames)):
            i = self.frames[k]
            if i not in self.decisions and any(f.get("flagged") for lab in self.labels.values()
                                               for f in lab["frames"] if int(f["index"]) == i):
                self.show(k)
                return

    @property
    def index(self) -> int:
        return self.frames[self.current]

    def show(self, k: int) -> None:
        if not self.frames:
            self.info.content = "no labelled frame: run `gt labels` first"
            return
        self.current = k
        if int(self.slider.value) != k:
            self.slider.value = k
        i = self.index
        # the note first: a note typed while the images below render is kept, not reset after it
        self.note.value = (self.decisions.get(i) or {}).get("note", "")
        self.colour.image = colour_view(self.session, self.labels, self.pos[i], i)
        self.mask.image = mask_view(self.session, self.labels, self.pos[i], i)
        self.plot.image = residual_plot(self.labels, self.decisions, i)
        self.info.content = frame_text(self.labels, i, self.decisions.get(i))  # last: the frame is shown
        T_wc = self.traj.get(i)
        if T_wc is not None:
            cam = self.session.depth_camera
            fov = 2 * np.arctan(cam.height_px / (2 * cam.fy_px))
            from viser.transforms import SO3

            self.frustum = self.server.scene.add_camera_frustum(
                "/camera", fov=float(fov), aspect=cam.width_px / cam.height_px, scale=0.05, color=LABEL_RGB,
                wxyz=SO3.from_matrix(T_wc[:3, :3]).wxyz, position=T_wc[:3, 3])

    def decide(self, decision: str | None) -> None:
        """Record (or clear, with None) the current frame's decision and save the review file."""
        i = self.index
        if decision is None:
            self.decisions.pop(i, None)
        else:
            self.decisions[i] = {"decision": decision, "note": self.note.value.strip()}
        with session_lock(self.session.root, command="gt review"):
            formats.write_review(self.session, self.decisions)
        self.decisions = formats.load_review(self.session)  # what was saved, times included
        self.show(self.current)


def open_review(server, session_dir) -> ReviewPage:
    """Build the review page of ``session_dir`` on a started server; the view starts behind the
    cameras, looking at the object, with the cameras' mean up direction up."""
    from .server import set_view

    page = ReviewPage(server, session_dir)
    T = np.array([t for t in page.traj.values() if t is not None])
    if len(T):
        target = T[:, :3, 3].mean(0)
        try:
            target = np.asarray(formats.load_object(page.session)["T_wo"], float)[:3, 3]
        except ToolkitError:  # no object yet: the cameras' centroid will do
            pass
        up = -T[:, :3, 1].mean(0)  # a camera's -y is its image's up
        eye = T[:, :3, 3].mean(0)
        set_view(server, target + 2.5 * (eye - target), target, up / np.linalg.norm(up))
    return page
