"""The 3D scene: ground grid and axes, robot and ghost models, path/trace lines, waypoint handles.

World frame REP-103 (x forward, y left, z up), metres. Node names (the browser test reads them
through ``window.__viserSceneTree``): ``/ground``, ``/world_axes``, ``/robot``, ``/ghost``,
``/path/planned``, ``/path/footprints`` (the robot's outline along the plan),
``/path/measured``, ``/ground/tick_x<k>`` / ``/ground/tick_y<k>`` (axis labels every metre),
``/floor_plan`` (an optional image under the grid), ``/arena`` (the wall at ±arena_half_size_m) with
``/arena/inner`` (the wall less the robot's radius: where its centre must stop) and
``/arena/label``, ``/wp/<i>`` (gizmo) with ``/wp/<i>/ball`` and
``/wp/<i>/label``. Replays use ``/replay/...`` in a client's own scene.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
import viser
from omniball.planner.arena import robot_radius_m
from omniball.planner.geometry import DriveGeometry
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint
from omniball.web.editing import wxyz_from_yaw, yaw_from_wxyz
from omniball.web.floor_plan import FloorPlan
from omniball.web.footprint import footprint_segments
from omniball.web.service import ConsoleStatus

FloatArray = npt.NDArray[np.float64]
Rgb = tuple[int, int, int]

ROBOT_COLOUR: Rgb = (70, 80, 95)
GHOST_COLOUR: Rgb = (80, 160, 255)
PLANNED_COLOUR: Rgb = (40, 110, 230)
MEASURED_COLOUR: Rgb = (230, 90, 30)
OVERLAY_COLOUR: Rgb = (150, 40, 180)
WAYPOINT_COLOUR: Rgb = (250, 190, 20)
SELECTED_COLOUR: Rgb = (230, 40, 40)
BALL_COLOUR: Rgb = (200, 200, 210)
ARENA_COLOUR: Rgb = (215, 38, 61)
ARENA_INNER_COLOUR: Rgb = (235, 140, 150)
FOOTPRINT_COLOUR: Rgb = (120, 150, 200)
#: Waypoint gizmos are this big on screen at any zoom (drei PivotControls ``fixed``: px).
GIZMO_PX = 110.0
GIZMO_LINE_WIDTH = 5.0
#: Lines keep at most this many points (older trace points are thinned).
MAX_LINE_POINTS = 2000


def polyline_segments(xy: FloatArray, z_m: float) -> FloatArray:
    """(N, 2) points → (N-1, 2, 3) segments at height ``z_m`` (an empty (0, 2, 3) if N < 2)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < 2:
        return np.zeros((0, 2, 3))
    p3 = np.column_stack([pts, np.full(pts.shape[0], z_m)])
    return np.stack([p3[:-1], p3[1:]], axis=1)


def square(half_size_m: float) -> FloatArray:
    """The closed outline of the square ±half_size_m: (5, 2) corner points in m."""
    h = half_size_m
    return np.array([[h, h], [-h, h], [-h, -h], [h, -h], [h, h]])


def thin(xy: FloatArray, max_points: int = MAX_LINE_POINTS) -> FloatArray:
    """Every k-th point of an (N, 2) array so at most ``max_points`` remain (the last is kept)."""
    n = xy.shape[0]
    if n <= max_points:
        return xy
    idx = np.linspace(0, n - 1, max_points).round().astype(np.int64)
    return xy[idx]


def chassis_radius_m(geometry: DriveGeometry) -> float:
    """Radius of the drawn chassis disc: the farthest ball plus a margin (m)."""
    return max(math.hypot(b.px_m, b.py_m) for b in geometry.balls) + 0.06


def add_robot(
    scene: viser.SceneApi, name: str, geometry: DriveGeometry, colour: Rgb, opacity: float | None
) -> viser.FrameHandle:
    """A robot model under ``name``: chassis disc, one sphere per ball, a heading arrow."""
    root = scene.add_frame(name, show_axes=False)
    r = chassis_radius_m(geometry)
    scene.add_cylinder(
        f"{name}/chassis", radius=r, height=0.04, color=colour, opacity=opacity, position=(0.0, 0.0, 0.1)
    )
    for i, b in enumerate(geometry.balls):
        scene.add_icosphere(
            f"{name}/ball_{i}", radius=0.045, color=BALL_COLOUR, opacity=opacity,
            position=(b.px_m, b.py_m, 0.045),
        )
    drive = np.array(
        [
            [[b.px_m, b.py_m, 0.13], [b.px_m + 0.08 * b.dir_x, b.py_m + 0.08 * b.dir_y, 0.13]]
            for b in geometry.balls
        ]
    )
    scene.add_arrows(f"{name}/drive_dirs", drive, (40, 200, 120), shaft_radius=0.006, head_radius=0.014,
                     head_length=0.025)
    scene.add_arrows(
        f"{name}/heading", np.array([[[0.0, 0.0, 0.14], [r + 0.15, 0.0, 0.14]]]), (230, 50, 50),
        shaft_radius=0.015, head_radius=0.04, head_length=0.08,
    )
    return root


GizmoCallback = Callable[[int, viser.TransformControlsEvent], None]
BallClickCallback = Callable[[int, viser.SceneNodePointerEvent[viser.IcosphereHandle]], None]


def _bind_gizmo(cb: GizmoCallback, index: int) -> Callable[[viser.TransformControlsEvent], None]:
    def handler(ev: viser.TransformControlsEvent) -> None:
        cb(index, ev)

    return handler


def _bind_click(
    cb: BallClickCallback, index: int
) -> Callable[[viser.SceneNodePointerEvent[viser.IcosphereHandle]], None]:
    def handler(ev: viser.SceneNodePointerEvent[viser.IcosphereHandle]) -> None:
        cb(index, ev)

    return handler


#: Pose changes below these are not sent (each send makes every browser render a frame).
POSE_EPS_M = 5e-4
POSE_EPS_RAD = math.radians(0.05)
#: The nudge that makes viser send a handle pose it believes unchanged (see move_waypoint).
POSE_NUDGE_M = 1e-3
POSE_NUDGE_RAD = 1e-3


def moved(before: Pose2D | None, after: Pose2D) -> bool:
    """True if ``after`` differs from ``before`` by more than the send thresholds."""
    if before is None:
        return True
    return (
        math.hypot(after.x_m - before.x_m, after.y_m - before.y_m) > POSE_EPS_M
        or abs(after.heading_rad - before.heading_rad) > POSE_EPS_RAD
    )


def set_pose(handle: viser.SceneNodeHandle, pose: Pose2D) -> None:
    handle.position = (pose.x_m, pose.y_m, 0.0)
    handle.wxyz = wxyz_from_yaw(pose.heading_rad)


class SceneView:
    """The shared scene of a :class:`viser.ViserServer` (every client sees the same nodes)."""

    def __init__(self, scene: viser.SceneApi, geometry: DriveGeometry, half_size_m: float) -> None:
        self._scene = scene
        self._half = half_size_m
        scene.set_up_direction("+z")
        # The HDRI environment map and shadow maps cost ~20× frame rate under software WebGL
        # (measured 1.3 → 33 fps in headless Chromium); plain lights look the same here.
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=False)
        size = 2.0 * half_size_m
        self.grid = scene.add_grid(
            "/ground", width=size, height=size, cell_size=0.5, section_size=1.0,
            plane_color=(235, 238, 242), plane_opacity=0.6, section_color=(120, 120, 130),
        )
        scene.add_frame("/world_axes", axes_length=0.6, axes_radius=0.015)
        self._axis_labels(half_size_m)
        self._add_boundary(half_size_m)
        self.geometry = geometry
        self._show_inner_boundary(geometry)
        self.robot = add_robot(scene, "/robot", geometry, ROBOT_COLOUR, None)
        self.ghost = add_robot(scene, "/ghost", geometry, GHOST_COLOUR, 0.35)
        self.ghost.visible = False
        self.planned = scene.add_line_segments(
            "/path/planned", np.zeros((1, 2, 3)), PLANNED_COLOUR, thickness=3.0, thickness_units="screen"
        )
        self.planned.visible = False
        self.footprints = scene.add_line_segments(
            "/path/footprints", np.zeros((1, 2, 3)), FOOTPRINT_COLOUR, thickness=1.5,
            thickness_units="screen",
        )
        self.footprints.visible = False
        self.measured = scene.add_line_segments(
            "/path/measured", np.zeros((1, 2, 3)), MEASURED_COLOUR, thickness=3.0, thickness_units="screen"
        )
        self.measured.visible = False
        self._robot_pose: Pose2D | None = None
        self._ghost_pose: Pose2D | None = None
        self.handles: list[viser.TransformControlsHandle] = []
        self._balls: list[viser.IcosphereHandle] = []
        self._selected: int | None = None

    def show_floor_plan(self, plan: FloorPlan) -> None:
        """The floor-plan image just under the grid (``/floor_plan``), the grid's plane made
        see-through so the plan shows."""
        w, h = plan.size_m
        cx, cy = plan.centre_m
        self._scene.add_image(
            "/floor_plan", plan.pixels(), render_width=w, render_height=h, format="png",
            cast_shadow=False, receive_shadow=False, position=(cx, cy, -0.003),
            # viser draws an image with its top at local -y (turned π about x, image rows
            # down); turning the node π about x too puts image up along world +y.
            wxyz=(0.0, 1.0, 0.0, 0.0),
        )
        self.grid.plane_opacity = 0.15

    def _axis_labels(self, half_size_m: float) -> None:
        """Both axes labelled every metre (``x 1 m`` … along +x/-x, ``y 1 m`` … along y)."""
        n = math.floor(half_size_m + 1e-9)
        for k in range(-n, n + 1):
            if k == 0:
                continue
            self._scene.add_label(f"/ground/tick_x{k}", f"x {k} m", position=(float(k), -0.15, 0.0))
            self._scene.add_label(f"/ground/tick_y{k}", f"y {k} m", position=(-0.15, float(k), 0.0))

    def _add_boundary(self, half_size_m: float) -> None:
        """The arena wall: a red square at ±half_size_m, labelled at one corner."""
        h = half_size_m
        self._scene.add_line_segments(
            "/arena", polyline_segments(square(h), 0.006), ARENA_COLOUR, thickness=0.06
        )
        self._scene.add_label(
            "/arena/label", f"arena ±{h:g} m", position=(h, h, 0.05), anchor="bottom-right"
        )

    def _show_inner_boundary(self, geometry: DriveGeometry) -> None:
        """Where the robot's centre stops: the wall less the robot's radius (thin line)."""
        inner = self._half - robot_radius_m(geometry)
        if inner <= 0.0:
            return
        self._scene.add_line_segments(
            "/arena/inner", polyline_segments(square(inner), 0.006), ARENA_INNER_COLOUR, thickness=0.015
        )

    def set_geometry(self, geometry: DriveGeometry) -> None:
        """Redraw robot and ghost (and the inner boundary) for another ball layout."""
        self.geometry = geometry
        self._show_inner_boundary(geometry)
        pose_pos, pose_wxyz, ghost_visible = self.robot.position, self.robot.wxyz, self.ghost.visible
        self._ghost_pose = None
        self.robot.remove()
        self.ghost.remove()
        self.robot = add_robot(self._scene, "/robot", geometry, ROBOT_COLOUR, None)
        self.ghost = add_robot(self._scene, "/ghost", geometry, GHOST_COLOUR, 0.35)
        self.robot.position, self.robot.wxyz = pose_pos, pose_wxyz
        self.ghost.visible = ghost_visible

    def show_robot(self, pose: Pose2D | None) -> None:
        if pose is not None and moved(self._robot_pose, pose):
            self._robot_pose = pose
            set_pose(self.robot, pose)

    def show_ghost(self, pose: Pose2D | None) -> None:
        if pose is None:
            if self.ghost.visible:
                self.ghost.visible = False
            return
        if moved(self._ghost_pose, pose):
            self._ghost_pose = pose
            set_pose(self.ghost, pose)
        if not self.ghost.visible:
            self.ghost.visible = True

    @staticmethod
    def _set_line(handle: viser.LineSegmentsHandle, xy: FloatArray | None, z_m: float) -> None:
        segs = polyline_segments(thin(xy), z_m) if xy is not None else np.zeros((0, 2, 3))
        if segs.shape[0] == 0:
            handle.visible = False
            return
        handle.points = segs.astype(np.float32)
        handle.visible = True

    def show_planned(self, xy: FloatArray | None) -> None:
        """The planned path (N, 2) in m, or None to hide it."""
        self._set_line(self.planned, xy, 0.01)

    def show_footprints(self, poses: FloatArray | None) -> None:
        """The robot's footprint at each (x m, y m, heading rad) row of ``poses``, or None to hide."""
        segs = None if poses is None else footprint_segments(poses, robot_radius_m(self.geometry))
        if segs is None or segs.shape[0] == 0:
            if self.footprints.visible:
                self.footprints.visible = False
            return
        self.footprints.points = segs.astype(np.float32)
        self.footprints.visible = True

    def show_measured(self, xy: FloatArray | None) -> None:
        """The executed trace (N, 2) in m, or None to hide it."""
        self._set_line(self.measured, xy, 0.015)

    def rebuild_waypoints(
        self,
        waypoints: Sequence[Waypoint],
        selected: int | None,
        on_gizmo: GizmoCallback,
        on_ball_click: BallClickCallback,
    ) -> None:
        """Make the handles match ``waypoints`` exactly: drop the extra ones, add missing ones,
        and send every handle's pose even when the server thinks it is unchanged (a browser
        keeps a dragged gizmo's own pose, so only an explicit message puts it back)."""
        n = len(waypoints)
        for h in self.handles[n:]:
            h.remove()
        del self.handles[n:], self._balls[n:]
        for i, w in enumerate(waypoints):
            if i >= len(self.handles):
                self._add_handle(i, on_gizmo, on_ball_click)
            self.move_waypoint(i, w)
        self._selected = None
        self.select(selected)

    def _add_handle(self, i: int, on_gizmo: GizmoCallback, on_ball_click: BallClickCallback) -> None:
        tc = self._scene.add_transform_controls(
            f"/wp/{i}", scale=GIZMO_PX, fixed=True, line_width=GIZMO_LINE_WIDTH,
            active_axes=(True, True, False), depth_test=False, disable_sliders=False,
            translation_limits=((-self._half, self._half), (-self._half, self._half), (0.0, 0.0)),
        )
        ball = self._scene.add_icosphere(
            f"/wp/{i}/ball", radius=0.06, color=WAYPOINT_COLOUR, position=(0.0, 0.0, 0.06)
        )
        self._scene.add_label(f"/wp/{i}/label", f"{i}", position=(0.0, 0.0, 0.22), anchor="bottom-center")
        self._scene.add_arrows(
            f"/wp/{i}/heading", np.array([[[0.0, 0.0, 0.02], [0.25, 0.0, 0.02]]]), WAYPOINT_COLOUR,
            shaft_radius=0.01, head_radius=0.03, head_length=0.06,
        )
        tc.on_update(_bind_gizmo(on_gizmo, i))
        ball.on_click(_bind_click(on_ball_click, i))
        self.handles.append(tc)
        self._balls.append(ball)

    def move_waypoint(self, index: int, waypoint: Waypoint) -> None:
        """Put one handle at ``waypoint``, always sending its pose: viser skips a pose equal to
        what the server last saw, but the browser may hold another (its own drag, a refused
        drag, a node re-created under the same name), so a nudged value goes first and the
        true one replaces it in the same send window (same node, same message slot)."""
        if 0 <= index < len(self.handles):
            h = self.handles[index]
            x, y, yaw = waypoint.x_m, waypoint.y_m, waypoint.heading_rad
            h.position = (x, y, POSE_NUDGE_M)
            h.position = (x, y, 0.0)
            h.wxyz = wxyz_from_yaw(yaw + POSE_NUDGE_RAD)
            h.wxyz = wxyz_from_yaw(yaw)

    def select(self, index: int | None) -> None:
        """Colour the selected waypoint's ball."""
        for i, ball in enumerate(self._balls):
            want = SELECTED_COLOUR if i == index else WAYPOINT_COLOUR
            if tuple(ball.color) != want:
                ball.color = want
        self._selected = index

    def handle_poses(self) -> list[tuple[float, float, float]]:
        """(x m, y m, heading rad) of every handle as the server last set or saw it."""
        return [(float(h.position[0]), float(h.position[1]), yaw_from_wxyz(h.wxyz)) for h in self.handles]


#: The live measured trace is resent at most this often (s); it is the heaviest message.
TRACE_RESEND_S = 0.25


class MeasuredTrace:
    """The measured path of the plan run that is driving, drawn as it grows (jogging does
    not replace it): a point per centimetre travelled, resent every TRACE_RESEND_S."""

    def __init__(self) -> None:
        self._run_id: int | None = None
        self._points: list[tuple[float, float]] = []
        self._sent_s = 0.0

    def follow(self, status: ConsoleStatus, scene: SceneView) -> None:
            # The executed trace is that of the last path run; jogging does not replace it.
            run = status.run
            if run is None or run.kind == "jog" or status.pose is None:
                return
            if run.run_id != self._run_id:
                self._run_id, self._points = run.run_id, []
            p = (status.pose.x_m, status.pose.y_m)
            if not self._points or math.dist(self._points[-1], p) > 0.01:
                self._points.append(p)
            now = time.monotonic()
            if len(self._points) >= 2 and now - self._sent_s >= TRACE_RESEND_S:
                self._sent_s = now
                scene.show_measured(np.array(self._points))
