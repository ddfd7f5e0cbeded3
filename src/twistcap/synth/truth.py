"""Ground truth written beside a synthetic recording, and reading it back for scoring.

Layout (inside the recording folder)::

    truth/scene.npz        body poses (T, B, 4, 4), primitive -> body, marker centres, joints, twist
    truth/markers.csv      frame,time_s,marker,x_m,y_m,z_m,n_px    (true centres, visible pixel counts)
    truth/joints.csv       frame,time_s,joint,x_m,y_m,z_m
    truth/twist.csv        frame,time_s,link,twist_increment_deg,twist_deg
    truth/labels/N.png     uint8 primitive label per pixel (0 = none)
    truth/depth/N.png      uint16 noise-free depth, metres = value / 10000
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..calib.camera import metres_to_units
from ..io.images import read_depth, read_label_png, write_png

TRUTH_DEPTH_SCALE = 10000.0


class TruthWriter:
    def __init__(self, root: Path, scene, *, images: bool = True) -> None:
        self.root = root
        self.scene = scene
        self.images = images
        root.mkdir(parents=True, exist_ok=True)
        if images:
            (root / "labels").mkdir(exist_ok=True)
            (root / "depth").mkdir(exist_ok=True)
        self.n_px = np.zeros((scene.T, len(scene.markers)), dtype=np.int64)
        self.primitive_names: list[str] = []
        self.primitive_bodies: list[str] = []

    def add(self, frame: int, render, primitives, owners) -> None:
        if not self.primitive_names:
            self.primitive_names = [p.name for p in primitives]
            self.primitive_bodies = list(owners)
        counts = np.bincount(render.labels.ravel(), minlength=len(primitives) + 1)
        for k, marker in enumerate(self.scene.markers):
            self.n_px[frame, k] = counts[self.primitive_names.index(marker.name) + 1]
        if self.images:
            write_png(self.root / "labels" / f"{frame:06d}.png", render.labels)
            write_png(self.root / "depth" / f"{frame:06d}.png", metres_to_units(render.depth, TRUTH_DEPTH_SCALE))

    def finish(self) -> None:
        sc = self.scene
        T = sc.T
        times = np.arange(T) / sc.motion.fps
        body_index = {b: i for i, b in enumerate(sc.bodies)}
        poses = np.stack([sc.body_poses[b] for b in sc.bodies], axis=1)
        twist_links = sorted(sc.twist_increments_deg)
        # The twist at the proximal (elbow) end: the whole sleeve's when it is rigid, else its profile's first knot.
        proximal = {link: np.degrees(sc.sleeve_profiles[link[0]][1][:, 0]) if link[0] in sc.sleeve_profiles
                    else np.cumsum(sc.twist_increments_deg[link]) for link in twist_links}
        sleeves = {}
        for side, (fractions, angles) in sc.sleeve_profiles.items():
            arm = sc.motion.arm(side)
            sleeves[f"sleeve_{side}_fractions"] = fractions
            sleeves[f"sleeve_{side}_angles"] = angles
            sleeves[f"sleeve_{side}_length"] = np.linalg.norm(arm.wrist - arm.elbow, axis=1)
        np.savez_compressed(
            self.root / "scene.npz",
            body_names=np.array(sc.bodies), body_poses=poses,
            primitive_names=np.array(self.primitive_names),
            primitive_bodies=np.array([body_index[b] for b in self.primitive_bodies]),
            marker_names=np.array([m.name for m in sc.markers]),
            marker_centres=np.stack([m.centres for m in sc.markers], axis=1), marker_n_px=self.n_px,
            joint_names=np.array(sorted(sc.joints)), joints=np.stack([sc.joints[j] for j in sorted(sc.joints)], 1),
            twist_links=np.array(twist_links),
            twist_increments_deg=np.stack([sc.twist_increments_deg[k] for k in twist_links], 1),
            twist_proximal_deg=np.stack([proximal[k] for k in twist_links], 1), fps=sc.motion.fps, **sleeves)
        with open(self.root / "markers.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "time_s", "marker", "x_m", "y_m", "z_m", "n_px"])
            for t in range(T):
                for k, m in enumerate(sc.markers):
                    w.writerow([t, f"{times[t]:.6f}", m.name, *(f"{v:.6f}" for v in m.centres[t]), self.n_px[t, k]])
        with open(self.root / "joints.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "time_s", "joint", "x_m", "y_m", "z_m"])
            for t in range(T):
                for j in sorted(sc.joints):
                    w.writerow([t, f"{times[t]:.6f}", j, *(f"{v:.6f}" for v in sc.joints[j][t])])
        with open(self.root / "twist.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "time_s", "link", "twist_increment_deg", "twist_deg"])
            for link in twist_links:
                inc = sc.twist_increments_deg[link]
                cum = np.cumsum(inc)
                for t in range(T):
                    w.writerow([t, f"{times[t]:.6f}", link, f"{inc[t]:.6f}", f"{cum[t]:.6f}"])


class SynthTruth:
    """Ground truth of a synthetic recording.

    Attributes
    ----------
    marker_names : list of str
    marker_centres : (T, N, 3) true marker centres, metres, camera frame
    marker_n_px : (T, N) visible pixels per marker
    joints : dict name -> (T, 3)
    twist_increments_deg : dict link -> (T,)
        Increments of the twist at the link's distal (wrist) end, what the hand follows.
    twist_proximal_deg : dict link -> (T,)
        Cumulative twist at the proximal (elbow) end: the same as the distal one for a rigid sleeve.
    """

    def __init__(self, recording: str | Path) -> None:
        self.path = Path(recording)
        npz = self.path / "truth" / "scene.npz"
        if not npz.exists():
            raise InputError(f"{self.path}: no ground truth (truth/scene.npz); is this a synthetic recording?")
        try:
            self._load(npz)
        except InputError:
            raise
        except Exception as exc:  # numpy and zipfile raise many kinds on a damaged archive
            raise InputError(f"{npz}: damaged ground-truth file ({type(exc).__name__})") from None

    def _load(self, npz: Path) -> None:
        with np.load(npz, allow_pickle=False) as data:
            self.body_names = [str(x) for x in data["body_names"]]
            self.body_poses = data["body_poses"]
            self.primitive_names = [str(x) for x in data["primitive_names"]]
            self.primitive_bodies = data["primitive_bodies"]
            self.marker_names = [str(x) for x in data["marker_names"]]
            self.marker_centres = data["marker_centres"]
            self.marker_n_px = data["marker_n_px"]
            self.joints = {str(n): data["joints"][:, k] for k, n in enumerate(data["joint_names"])}
            self.twist_increments_deg = {str(n): data["twist_increments_deg"][:, k]
                                         for k, n in enumerate(data["twist_links"])}
            self.twist_proximal_deg = {str(n): data["twist_proximal_deg"][:, k] if "twist_proximal_deg" in data
                                       else np.cumsum(data["twist_increments_deg"][:, k])
                                       for k, n in enumerate(data["twist_links"])}
            self.sleeves = {k.split("_")[1]: (data[f"sleeve_{k.split('_')[1]}_fractions"],
                                              data[f"sleeve_{k.split('_')[1]}_angles"],
                                              data[f"sleeve_{k.split('_')[1]}_length"])
                            for k in data.files if k.startswith("sleeve_") and k.endswith("_fractions")}
            self.fps = float(data["fps"])
        self.n_frames = self.body_poses.shape[0]

    def twist_deg(self, link: str) -> np.ndarray:
        """Cumulative twist (T,) in degrees."""
        return np.cumsum(self.twist_increments_deg[link])

    def labels(self, frame: int) -> np.ndarray:
        return read_label_png(self.path / "truth" / "labels" / f"{frame:06d}.png")

    def depth(self, frame: int) -> np.ndarray:
        """Noise-free depth (H, W) float64 metres, NaN where nothing was hit."""
        d = read_depth(self.path / "truth" / "depth" / f"{frame:06d}.png").astype(np.float64) / TRUTH_DEPTH_SCALE
        d[d <= 0] = np.nan
        return d

    def body_of_label(self, labels: np.ndarray) -> np.ndarray:
        """Body index per label (-1 for label 0)."""
        lut = np.concatenate([[-1], self.primitive_bodies])
        return lut[labels]

    def flow(self, frame_a: int, frame_b: int, pixels: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
        """Exact 3D flow of the surface seen at integer ``pixels`` (M, 2) (u, v) in ``frame_a``.

        Returns (start, end), each (M, 3) metres: the true surface point at ``frame_a`` and the same
        material point at ``frame_b``. NaN where the pixel sees nothing.
        """
        from ..calib.camera import unproject

        pixels = np.asarray(pixels)
        u = np.rint(pixels[:, 0]).astype(int)
        v = np.rint(pixels[:, 1]).astype(int)
        z = self.depth(frame_a)[v, u]
        start = unproject(np.stack([u, v], -1).astype(float), z, camera)
        body = self.body_of_label(self.labels(frame_a)[v, u])
        end = np.full_like(start, np.nan)
        for b in np.unique(body[body >= 0]):
            sel = body == b
            name = self.body_names[b]
            if name.endswith("_SLEEVE") and name[0] in self.sleeves:  # each section turns by its own twist
                fractions, angles, length = self.sleeves[name[0]]
                local = start[sel] @ self.body_poses[frame_a, b][:3, :3] - \
                    self.body_poses[frame_a, b][:3, 3] @ self.body_poses[frame_a, b][:3, :3]
                f = local[:, 0] / length[frame_a]
                turn = np.interp(f, fractions, angles[frame_b]) - np.interp(f, fractions, angles[frame_a])
                c, s = np.cos(turn), np.sin(turn)
                local = np.stack([local[:, 0], c * local[:, 1] - s * local[:, 2], s * local[:, 1] + c * local[:, 2]],
                                 axis=1)
                end[sel] = local @ self.body_poses[frame_b, b][:3, :3].T + self.body_poses[frame_b, b][:3, 3]
                continue
            rel = self.body_poses[frame_b, b] @ np.linalg.inv(self.body_poses[frame_a, b])
            end[sel] = start[sel] @ rel[:3, :3].T + rel[:3, 3]
        return start, end
