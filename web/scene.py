"""The 3D scene: one avatar per suit, the floor under them, and the cameras that follow them.

Every node lives on the viser server (not per client): several browsers see the same scene and
a reloaded page comes back to it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import viser

from margsuit.server.transport import messages
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.segments import INDEX, SEGMENTS
from margsuit.web import shapes

SUIT_SPACING = 1.2  # m between avatars, side by side along y
COLORS = {"center": (150, 150, 165), "left": (40, 110, 235), "right": (235, 105, 35)}
SILENT_COLOR = (210, 40, 40)
JOINT_COLOR = (45, 45, 50)
FOLLOW_STEP_M = 0.01  # the camera moves once the avatars have moved this far
FLOOR_LENGTH_M = 8.0  # along x; the floor moves with the avatars in whole sections (1 m), so they never walk off it
FLOOR_SECTION_M = 1.0


def _root_of(pose: messages.Pose | None) -> np.ndarray:
    """A pose's pelvis position, or the mean of its joints without a pelvis; zero without a pose."""
    if pose is None or not pose.positions:
        return np.zeros(3)
    if "pelvis" in pose.segments:
        return np.asarray(pose.positions[pose.segments.index("pelvis")], dtype=float)
    return np.mean(pose.positions, axis=0)


@dataclasses.dataclass
class _Avatar:
    """Scene handles of one suit, and the pose they show."""

    name: str
    offset: np.ndarray  # where the avatar stands in the scene, m
    frames: dict[str, viser.FrameHandle] = dataclasses.field(default_factory=dict)
    shapes: dict[str, viser.MeshHandle] = dataclasses.field(default_factory=dict)
    joints: dict[str, viser.MeshHandle] = dataclasses.field(default_factory=dict)
    built_ends: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    label: viser.LabelHandle | None = None
    pose: messages.Pose | None = None  # the one drawn last
    silent: frozenset[str] = frozenset()


class Scene:
    """Avatars, floor and camera framing of the suits on one viser server."""

    def __init__(self, server: viser.ViserServer, suits: Sequence[str], body_height: float, shadows: bool) -> None:
        self.server = server
        self.body_height = body_height
        self.shadows = shadows
        body = BodyModel.from_height(body_height)
        self._end_offsets = {name: body.ends[INDEX[name]] for name in SEGMENTS}
        n = len(suits)
        self.avatars = {
            name: _Avatar(name, np.array([0.0, (k - (n - 1) / 2) * SUIT_SPACING, 0.0])) for k, name in enumerate(suits)
        }
        self.floor: viser.SceneNodeHandle | None = None
        self._followed: np.ndarray | None = None  # the avatars' roots' centre (x, y, 0) the cameras follow
        self._follow_offset = np.zeros(3)  # the cameras' look-at point from that centre

    def build(self) -> None:
        server = self.server
        server.scene.set_up_direction("+z")
        width = max(6.0, SUIT_SPACING * len(self.avatars) + 4.0)
        self.floor = server.scene.add_grid(
            "/floor",
            width=FLOOR_LENGTH_M,
            height=width,
            plane="xy",
            cell_size=0.25,
            section_size=FLOOR_SECTION_M,
            shadow_opacity=0.2 if self.shadows else 0.0,
        )
        joint_vertices, joint_faces = shapes.sphere_mesh(0.013 * self.body_height)
        for avatar in self.avatars.values():
            server.scene.add_frame(f"/{avatar.name}", show_axes=False, position=avatar.offset)
            avatar.label = server.scene.add_label(
                f"/{avatar.name}/label", avatar.name, position=(0.0, 0.0, 1.1 * self.body_height), anchor="bottom-center"
            )
            for segment in SEGMENTS:
                avatar.frames[segment] = server.scene.add_frame(
                    f"/{avatar.name}/{segment}",
                    show_axes=False,
                    axes_length=0.12,
                    axes_radius=0.006,
                    visible=False,
                )
                avatar.joints[segment] = server.scene.add_mesh_simple(
                    f"/{avatar.name}/{segment}/joint",
                    joint_vertices,
                    joint_faces,
                    color=JOINT_COLOR,
                    cast_shadow=self.shadows,
                    receive_shadow=self.shadows,
                )
        self.frame_camera(initial=True)

    def node(self, suit: str, segment: str) -> viser.FrameHandle:
        """The scene node that carries one segment (position = proximal joint, wxyz = q_E_B)."""
        return self.avatars[suit].frames[segment]

    def shape(self, suit: str, segment: str) -> viser.MeshHandle | None:
        """The segment's capsule mesh, once a pose has shown its length."""
        return self.avatars[suit].shapes.get(segment)

    # ------------------------------------------------------------- avatars

    def draw(self, poses: Sequence[tuple[str, messages.Pose]]) -> None:
        """Move avatars to new poses in one atomic update (one update per segment)."""
        first = any(self.avatars[suit].pose is None for suit, _ in poses)
        with self.server.atomic():
            for suit, pose in poses:
                self._draw(self.avatars[suit], pose)
        if first:  # a suit's first pose: the cameras look at every avatar drawn so far
            self.frame_camera(initial=True, clients=True)

    def _draw(self, avatar: _Avatar, pose: messages.Pose) -> None:
        avatar.pose = pose
        q_E_B = np.asarray(pose.q, dtype=np.float64)
        positions = np.asarray(pose.positions, dtype=np.float64)
        ends = shapes.segment_ends(pose.segments, q_E_B, positions, self._end_offsets)
        present = set(pose.segments)
        for i, segment in enumerate(pose.segments):
            frame = avatar.frames.get(segment)
            if frame is None:
                continue
            if shapes.ends_changed(avatar.built_ends.get(segment), ends[segment]):
                self._build_segment(avatar, segment, ends[segment])
            frame.position = positions[i]
            frame.wxyz = q_E_B[i]
            if not frame.visible:
                frame.visible = True
        for segment, frame in avatar.frames.items():
            if segment not in present and frame.visible:
                frame.visible = False
        if avatar.label is not None and "pelvis" in present:
            pelvis = positions[pose.segments.index("pelvis")]
            avatar.label.position = (pelvis[0], pelvis[1], 1.1 * self.body_height)

    def _build_segment(self, avatar: _Avatar, segment: str, ends: np.ndarray) -> None:
        vertices, faces = shapes.segment_mesh(segment, ends, self.body_height)
        avatar.shapes[segment] = self.server.scene.add_mesh_simple(
            f"/{avatar.name}/{segment}/shape",
            vertices,
            faces,
            color=self._color(avatar, segment),
            cast_shadow=self.shadows,
            receive_shadow=self.shadows,
        )
        avatar.built_ends[segment] = ends.copy()

    def _color(self, avatar: _Avatar, segment: str) -> tuple[int, int, int]:
        return SILENT_COLOR if segment in avatar.silent else COLORS[shapes.side_of(segment)]

    def mark_silent(self, silent: dict[str, frozenset[str]]) -> None:
        """Paint the segments of silent sensors red, the others in their side's colour."""
        for suit, segments in silent.items():
            avatar = self.avatars[suit]
            avatar.silent = segments
            for segment, mesh in avatar.shapes.items():
                color = self._color(avatar, segment)
                if tuple(mesh.color) != color:
                    mesh.color = color

    def show_axes(self, shown: bool) -> None:
        for avatar in self.avatars.values():
            for frame in avatar.frames.values():
                frame.show_axes = shown

    # ------------------------------------------------------------- floor and cameras

    def _centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the avatars are on the floor (x, y, 0), m, as drawn (suit offsets included): the
        mean of all their joints (what the framing looks at) and of their roots (what the follow
        tracks: the pelvis, which a swinging limb does not move)."""
        poses = [(avatar.offset, avatar.pose) for avatar in self.avatars.values()]
        joints = np.mean(
            [offset + (np.mean(pose.positions, axis=0) if pose and pose.positions else 0.0) for offset, pose in poses], axis=0
        )
        roots = np.mean([offset + _root_of(pose) for offset, pose in poses], axis=0)
        return np.array([joints[0], joints[1], 0.0]), np.array([roots[0], roots[1], 0.0])

    def frame_camera(self, initial: bool = False, clients: bool = False) -> None:
        """Point the camera at the avatars: for new pages, and optionally for open ones."""
        centre, self._followed = self._centres()
        look_at = centre + np.array([0.0, 0.0, 0.5 * self.body_height])
        self._follow_offset = look_at - self._followed  # the look-at point, from the roots' centre
        spread = SUIT_SPACING * (len(self.avatars) - 1) + self.body_height
        distance = 0.8 * spread + 1.4
        position = look_at + np.array([distance, -0.45 * distance, 0.35 * distance])
        if initial:
            self.server.initial_camera.position = position
            self.server.initial_camera.look_at = look_at
            self.server.initial_camera.up = (0.0, 0.0, 1.0)
        if clients:
            for client in self.server.get_clients().values():
                with client.atomic():
                    client.camera.position = position
                    client.camera.look_at = look_at
                    client.camera.up_direction = (0.0, 0.0, 1.0)

    def move_floor(self) -> None:
        """Keep the floor under walking avatars: its centre on the section (1 m) nearest to theirs,
        so its lines stay where they were on the ground and only its edges move."""
        if self.floor is None:
            return
        centre = np.round(self._centres()[1][:2] / FLOOR_SECTION_M) * FLOOR_SECTION_M
        current = np.asarray(self.floor.position, dtype=float)[:2]
        if not np.allclose(current, centre):
            self.floor.position = (float(centre[0]), float(centre[1]), 0.0)

    def follow(self) -> None:
        """Avatars that walk (root by foot contact) carry the cameras along: each camera keeps
        its user's orbit (direction and distance) around the avatars' centre."""
        if self._followed is None:
            return
        _, roots = self._centres()
        if np.hypot(*(roots - self._followed)[:2]) < FOLLOW_STEP_M:
            return
        self._followed = roots
        look_at = roots + self._follow_offset
        camera = self.server.initial_camera
        orbit = np.asarray(camera.position) - np.asarray(camera.look_at)
        camera.position, camera.look_at = look_at + orbit, look_at
        for client in self.server.get_clients().values():
            try:
                orbit = np.asarray(client.camera.position) - np.asarray(client.camera.look_at)
            except AssertionError:  # the page has not reported its camera yet: it opens on initial_camera
                continue
            # Absolute, not a step: a camera the page reports late is not moved twice. (Setting
            # the position moves viser's look-at along; the look-at is set after it.)
            with client.atomic():
                client.camera.position = look_at + orbit
                client.camera.look_at = look_at

    def on_client_connect(self, client: viser.ClientHandle) -> None:
        # A new page starts on the avatars as they stand now, the camera state known from the
        # start (a page reports its camera a moment later; the follow moves it from this one).
        camera = self.server.initial_camera
        with client.atomic():
            client.camera.position = camera.position
            client.camera.look_at = camera.look_at
            client.camera.up_direction = camera.up
