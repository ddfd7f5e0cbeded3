"""The synthetic subject: bodies, markers, textures and their poses per frame.

Markers sit on the skin, offset from the joint centres. The elbow marker (lateral epicondyle, on the
flexion axis) and the wrist marker (ulnar styloid, about which the radius turns) do not turn with
forearm twist: they are fixed in the forearm's non-twisting frame (its axis with a parallel-transported
reference), while the sleeve and the hand turn with the twist. The shoulder marker sits on the acromion,
fixed to the torso.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import axis_angle_matrix, frame_from_axis, normalize, rigid, transport
from ..types import CameraModel
from .motion import SceneMotion
from .render import Lighting, Primitive
from .textures import hsv_to_rgb01, patch_texture, relief_map, sleeve_print

UPPER_ARM_RADIUS = 0.042
SHOULDER_SPHERE = 0.05
ELBOW_SPHERE = 0.042
FOREARM_SEMI_AXES = {"elliptic": (0.036, 0.028),  # along the material reference (radial-ulnar), and across it
                     "round": (0.032, 0.032)}
HAND_HALF = (0.085, 0.042, 0.016)
HAND_GAP = 0.012
TORSO_HALF = (0.16, 0.26, 0.11)  # right, up, forward
HEAD_RADIUS = 0.10
WALL_BEHIND_M = 1.3
MARKER_CLEARANCE = 0.003

#: Default marker colours (OpenCV HSV). "distinct": six colours; "shared": the same three on both arms.
DISTINCT_COLORS = {
    "R_SHOULDER": (0, 215, 225), "R_ELBOW": (60, 215, 205), "R_WRIST": (27, 215, 235),
    "L_SHOULDER": (150, 190, 215), "L_ELBOW": (115, 215, 220), "L_WRIST": (90, 215, 205),
}
SHARED_COLORS = {"SHOULDER": (0, 215, 225), "ELBOW": (60, 215, 205), "WRIST": (27, 215, 235)}
JOINTS = ("SHOULDER", "ELBOW", "WRIST")


@dataclass(frozen=True, eq=False)
class MarkerTrack:
    name: str
    joint: str
    side: str
    hsv: tuple[int, int, int]
    centres: np.ndarray  # (T, 3)
    rotations: np.ndarray  # (T, 3, 3) frame the marker is fixed in


class SceneModel:
    """Builds per-frame primitives and the ground truth of a synthetic recording."""

    def __init__(self, config, motion: SceneMotion, camera: CameraModel) -> None:
        self.config = config
        self.motion = motion
        self.camera = camera
        self.T = motion.n_frames
        rng = np.random.default_rng(config.seed)
        self._textures(rng)
        self.bodies: list[str] = ["wall", "torso"]
        self.body_poses: dict[str, np.ndarray] = {
            "wall": np.tile(np.eye(4), (self.T, 1, 1)),
            "torso": rigid(motion.torso_rotation, motion.torso_origin),
        }
        self.markers: list[MarkerTrack] = []
        self.arm_frames: dict[str, dict[str, np.ndarray]] = {}
        self.joints: dict[str, np.ndarray] = {}
        self.twist_increments_deg: dict[str, np.ndarray] = {}
        self.semi_axes = FOREARM_SEMI_AXES[config.forearm_section]
        # Non-rigid sleeves: per side, the fractions along the forearm (K,) and the sleeve's twist there (T, K),
        # radians from frame 0; the sleeve is then drawn in the untwisted frame with its sections turned.
        self.sleeve_profiles: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for arm in motion.arms:
            self._arm(arm)
        self._check_hide()

    # --- construction --------------------------------------------------------------------------------
    def _textures(self, rng: np.random.Generator) -> None:
        c = self.config
        # Wall: 1.2 m per 512 texels, blotches of ~5 cm, muted. Shirt and upper sleeves: one bluish
        # garment. Forearm sleeves: multicoloured patches (the "invisible markers"), ~1 cm by default.
        self.wall_texture = patch_texture(rng, (512, 512), n_colors=8, scale_px=20, max_saturation=60,
                                          value_range=(60, 170))
        self.shirt_texture = patch_texture(rng, (256, 256), n_colors=4, scale_px=14, max_saturation=70,
                                           value_range=(90, 200), hue_range=(100, 125))
        self.upper_texture = self.shirt_texture
        self.sleeve_texture = {}
        self.sleeve_relief = {}
        for side in ("R", "L"):
            if c.sleeve == "textured":
                self.sleeve_texture[side] = sleeve_print(rng, c.sleeve_contrast, c.sleeve_patch_m)
            else:
                self.sleeve_texture[side] = None
            self.sleeve_relief[side] = (relief_map(rng, (256, 256), amplitude_m=c.sleeve_relief_m)
                                        if c.sleeve_relief_m > 0 else None)
        self.plain_sleeve_albedo = hsv_to_rgb01([105, 40, 150])[0]
        self.upper_albedo = self.upper_texture.mean(axis=(0, 1))
        self.glove_albedo = hsv_to_rgb01([12, 55, 200])[0]
        self.head_albedo = hsv_to_rgb01([10, 60, 190])[0]

    def _marker_color(self, side: str, joint: str) -> tuple[int, int, int]:
        name = f"{side}_{joint}"
        for mc in self.config.marker_colors:
            if mc.name == name:
                return mc.hsv
        if self.config.marker_palette == "shared":
            return SHARED_COLORS[joint]
        return DISTINCT_COLORS[name]

    def _arm(self, arm) -> None:
        s = arm.side
        T = self.T
        r_m = self.config.marker_radius_m
        up_axis = normalize(arm.elbow - arm.shoulder)
        fore_axis = normalize(arm.wrist - arm.elbow)
        forward0 = self.motion.torso_rotation[0][:, 2]
        U = frame_from_axis(up_axis, transport(up_axis, forward0 + 1e-6))
        M = frame_from_axis(fore_axis, arm.forearm_reference)
        P = frame_from_axis(fore_axis, transport(fore_axis, arm.forearm_reference[0]))
        self.arm_frames[s] = {"upper": U, "forearm": M, "forearm_untwisted": P}
        self.body_poses[f"{s}_UPPERARM"] = rigid(U, arm.shoulder)
        self.body_poses[f"{s}_FOREARM"] = rigid(M, arm.elbow)
        self.bodies += [f"{s}_UPPERARM", f"{s}_FOREARM"]
        self.joints.update({f"{s}_SHOULDER": arm.shoulder, f"{s}_ELBOW": arm.elbow, f"{s}_WRIST": arm.wrist})
        self.twist_increments_deg[f"{s}_FOREARM"] = arm.twist_increments_deg()
        if self.config.twist_profile != "rigid":
            self.sleeve_profiles[s] = self._sleeve_profile(arm)
            self.bodies.append(f"{s}_SLEEVE")
            self.body_poses[f"{s}_SLEEVE"] = rigid(P, arm.elbow)

        # Shoulder marker on the acromion: up and a little forward of the joint, fixed to the torso.
        Rt = self.motion.torso_rotation
        local = normalize(np.array([0.0, 1.0, 0.35])) * (SHOULDER_SPHERE + r_m + MARKER_CLEARANCE)
        sh_centre = arm.shoulder + np.einsum("tij,j->ti", Rt, local)
        # Elbow and wrist markers: fixed in the untwisted forearm frame, on the side the camera sees most of the
        # time (the mean, in that frame, of the direction towards the camera over the recording).
        def camera_side(joint_pos: np.ndarray, tilt_deg: float) -> np.ndarray:
            view = normalize(-joint_pos)
            view = view - np.sum(view * P[:, :, 0], axis=1, keepdims=True) * P[:, :, 0]
            local = np.einsum("tji,tj->ti", P, normalize(view)).mean(axis=0)
            local[0] = 0.0
            local = local / np.linalg.norm(local)
            turn = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(tilt_deg))
            return turn @ local

        taper = self.config.forearm_taper  # the section at the elbow and the wrist against its middle's
        el_local = camera_side(arm.elbow, 12.0) * (max(ELBOW_SPHERE, *self.semi_axes) * (1 + 0.5 * taper) + r_m
                                                   + MARKER_CLEARANCE)
        wr_local = camera_side(arm.wrist, -8.0) * (max(self.semi_axes) * (1 - 0.5 * taper) + r_m + MARKER_CLEARANCE)
        el_centre = arm.elbow + np.einsum("tij,j->ti", P, el_local)
        wr_centre = arm.wrist + np.einsum("tij,j->ti", P, wr_local)
        for joint, centre, rot in (("SHOULDER", sh_centre, Rt), ("ELBOW", el_centre, P), ("WRIST", wr_centre, P)):
            name = f"{s}_{joint}"
            self.markers.append(MarkerTrack(name, joint, s, self._marker_color(s, joint), centre, rot))
            self.bodies.append(f"marker:{name}")
            self.body_poses[f"marker:{name}"] = rigid(rot, centre)

    def _sleeve_profile(self, arm) -> tuple[np.ndarray, np.ndarray]:
        """Fractions along the forearm (K,) and the sleeve's twist there (T, K), radians from frame 0: from none
        at the elbow to the hand's twist at the wrist, linear or as the fraction's square (knots every tenth,
        linear between them), or the motion CSV's profile."""
        twist = np.radians(np.cumsum(arm.twist_increments_deg()))  # the hand's (wrist's) twist from frame 0
        if self.config.twist_profile == "linear":
            return np.array([0.0, 1.0]), np.stack([np.zeros_like(twist), twist], axis=1)
        if self.config.twist_profile == "quadratic":
            fractions = np.linspace(0.0, 1.0, 11)
            return fractions, twist[:, None] * fractions ** 2
        if arm.twist_profile is None:
            raise InputError(f"twist_profile = 'csv': the motion CSV has no {arm.side}_TWIST_deg@F columns")
        fractions, angles_deg = arm.twist_profile
        return fractions, np.radians(angles_deg - angles_deg[:1])

    def lighting(self, frame: int) -> Lighting:
        """The light of ``frame`` (it may move during the recording)."""
        c = self.config.lighting
        return Lighting(c.light_at(frame, self.T, self.motion.fps), c.ambient, c.specular, c.shininess)

    @property
    def static_lighting(self) -> bool:
        return self.config.lighting.moving_deg == 0

    def _check_hide(self) -> None:
        names = {m.name for m in self.markers}
        for span in self.config.hide:
            if span.marker not in names:
                raise InputError(f"hide: unknown marker {span.marker!r} (markers: {', '.join(sorted(names))})")
            if not 0 <= span.start < span.stop:
                raise InputError(f"hide: {span.marker}: need 0 <= start < stop, got {span.start}..{span.stop}")

    def background(self, cam_from_world: np.ndarray | None = None):
        """Render of the static primitives (the wall), to pass to :func:`render` as ``background``."""
        from ..calib.camera import ray_map
        from .render import render

        prims, _ = self.primitives(0, cam_from_world)
        # Same list order as the per-frame primitives, so labels agree; moving ones are zero-sized here.
        for k, p in enumerate(prims):
            if not p.static:
                p.dims = tuple(0.0 for _ in p.dims)
        return render(prims, self.camera, ray_map(self.camera), lighting=self.lighting(0))

    def hidden(self, name: str, frame: int) -> bool:
        return any(s.marker == name and s.start <= frame < s.stop for s in self.config.hide)

    # --- per frame -----------------------------------------------------------------------------------
    def primitives(self, frame: int, cam_from_world: np.ndarray | None = None) -> tuple[list[Primitive], list[str]]:
        """Primitives of ``frame`` (fixed order across frames) and the body each belongs to."""
        E = np.eye(4) if cam_from_world is None else cam_from_world
        prims: list[Primitive] = []
        owner: list[str] = []

        def add(prim: Primitive, body: str, visible: bool = True) -> None:
            if prim.kind != "wall":
                prim.R = E[:3, :3] @ prim.R
                prim.t = E[:3, :3] @ prim.t + E[:3, 3]
            else:  # the wall stays fronto-parallel; its texture shifts with the camera (parallax)
                prim.t = E[:3, 3].copy()
            if not visible:
                prim.dims = tuple(0.0 for _ in prim.dims)
            prims.append(prim)
            owner.append(body)

        m = self.motion
        wall_z = float(np.max(m.torso_origin[:, 2])) + WALL_BEHIND_M
        add(Primitive("wall", np.eye(3), np.zeros(3), (wall_z,), texture=self.wall_texture, texture_period_m=1.2,
                      name="wall", static=True), "wall")
        Rt, ot = m.torso_rotation[frame], m.torso_origin[frame]
        torso_centre = ot + Rt @ np.array([0.0, -TORSO_HALF[1] - 0.03, -0.02])
        add(Primitive("box", Rt, torso_centre, TORSO_HALF, texture=self.shirt_texture, texture_period_m=0.3,
                      name="torso"), "torso")
        add(Primitive("sphere", Rt, ot + Rt @ np.array([0.0, 0.21, 0.0]), (HEAD_RADIUS,), albedo=self.head_albedo,
                      name="head"), "torso")
        for arm in m.arms:
            s = arm.side
            fr = self.arm_frames[s]
            U, M = fr["upper"][frame], fr["forearm"][frame]
            upper_len = float(np.linalg.norm(arm.elbow[frame] - arm.shoulder[frame]))
            fore_len = float(np.linalg.norm(arm.wrist[frame] - arm.elbow[frame]))
            add(Primitive("cylinder", U, arm.shoulder[frame], (upper_len, UPPER_ARM_RADIUS, UPPER_ARM_RADIUS),
                          texture=self.upper_texture, name=f"{s}_upperarm"), f"{s}_UPPERARM")
            add(Primitive("sphere", U, arm.shoulder[frame], (SHOULDER_SPHERE,), texture=None,
                          albedo=self.upper_albedo, name=f"{s}_shoulder"), f"{s}_UPPERARM")
            add(Primitive("sphere", M, arm.elbow[frame], (ELBOW_SPHERE,),
                          albedo=self.upper_albedo, name=f"{s}_elbow"), f"{s}_FOREARM")
            sleeve = self.sleeve_texture[s]
            frame_R, body, section = M, f"{s}_FOREARM", None
            if s in self.sleeve_profiles:  # drawn untwisted, each section turned by the profile
                fractions, angles = self.sleeve_profiles[s]
                frame_R, body, section = fr["forearm_untwisted"][frame], f"{s}_SLEEVE", (fractions * fore_len,
                                                                                          angles[frame])
            add(Primitive("cylinder", frame_R, arm.elbow[frame], (fore_len, *self.semi_axes), texture=sleeve,
                          albedo=None if sleeve is not None else self.plain_sleeve_albedo,
                          relief=self.sleeve_relief[s], section_twist=section, taper=self.config.forearm_taper,
                          name=f"{s}_forearm"), body)
            hand_centre = arm.elbow[frame] + M @ np.array([fore_len + HAND_GAP + HAND_HALF[0], 0.0, 0.0])
            add(Primitive("box", M, hand_centre, HAND_HALF, albedo=self.glove_albedo, name=f"{s}_hand"),
                f"{s}_FOREARM")
        for marker in self.markers:
            add(Primitive("sphere", marker.rotations[frame], marker.centres[frame], (self.config.marker_radius_m,),
                          albedo=hsv_to_rgb01(marker.hsv)[0], name=marker.name),
                f"marker:{marker.name}", visible=not self.hidden(marker.name, frame))
        return prims, owner
