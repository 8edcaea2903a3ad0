"""The viewer's state and actions: live play of a :class:`Session`, replay and comparison of recordings.

:class:`ViewerApp` is a plain class: the GUI panel's callbacks call its methods (``play()``,
``pause()``, ``step()``, ``reset(seed)``, ``swap_pedestrians(...)``, ``set_controller(...)``,
``seek(t)``, ...), and so can tests, without a browser. Every method takes the app's lock, since
viser runs callbacks on its own threads while :meth:`run` ticks on the caller's.

Every choice a method takes from the panel (a controller, a pedestrian policy, a recording to save
or replay) is checked against the app's :class:`~marl_crowd.viewer.access.ViewerAccess` first: the
browser only picks among what the command line allowed, whatever a client sends.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import viser

from marl_crowd.viewer.access import MAX_PEDESTRIANS, Refused, ViewerAccess, accept_values_only
from marl_crowd.viewer.panel import ControlPanel, display_name
from marl_crowd.viewer.recording import Frame, Recording, load_recording, save_recording
from marl_crowd.viewer.scene import OVERLAYS, SceneView
from marl_crowd.viewer.session import Session

WORLD_GAP = 2.0  # m between two worlds drawn side by side
CAMERA_FOV = math.radians(30.0)  # a narrow field of view keeps the top-down picture close to a map
CAMERA_MARGIN = 1.5  # m around the arenas
VIEW_ASPECT = 1.2  # width / height of the canvas assumed when fitting side-by-side worlds


def top_down_camera(width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera above the origin, looking down -z, that fits a
    ``width`` x ``height`` m region (plus margin) into the vertical field of view."""
    extent = max(height, width / VIEW_ASPECT) / 2 + CAMERA_MARGIN
    return np.array([0.0, 0.0, extent / math.tan(CAMERA_FOV / 2)]), np.zeros(3)


class ViewerApp:
    """A viser scene of the live ``session``, or of one or two recordings being replayed; the panel
    chooses from ``access`` (default: the registered controllers and ``session``'s, recordings in
    :data:`~marl_crowd.viewer.access.DEFAULT_OUT_DIR`)."""

    def __init__(self, server: viser.ViserServer, session: Session, access: ViewerAccess | None = None) -> None:
        self.server, self.session = server, session
        self.access = access or ViewerAccess.build(session.controller_name, session.world.config.pedestrians.policy)
        self.access.controller(session.controller_name)  # the live controller must be one the panel can show
        accept_values_only(server)
        self.lock = threading.RLock()
        self.playing = False
        self.speed = 1.0  # x real time
        self.overlays = dict.fromkeys(OVERLAYS, True)
        self.recordings: list[Recording] = []  # replayed; empty in live mode
        self.time = 0  # replayed frame index
        self.message = ""  # the outcome of the last action the panel reports
        self.views: list[SceneView] = []
        scene = server.scene
        scene.set_up_direction("+z")
        # no environment map (an HDRI to load; the viewer must work offline): flat ambient light
        # keeps the agents' colours close to their RGB values, which the browser test relies on
        scene.configure_environment_map(None)
        scene.configure_default_lights(False)
        scene.add_light_ambient("/ambient", intensity=1.6)
        self.panel = ControlPanel(server.gui, self)
        self._layout([None])

    # ------------------------------------------------------------------ what is shown

    @property
    def live(self) -> bool:
        return not self.recordings

    @property
    def length(self) -> int:
        """Frames of the longest replayed recording (live: frames so far)."""
        return max(map(len, self.recordings)) if self.recordings else len(self.session.frames)

    def shown(self) -> list[tuple[Frame, np.ndarray, dict[str, Any]]]:
        """(frame, trail (T, N, 2), meta) of every world on screen, left to right."""
        if self.live:
            recording = self.session.recording()
            return [(recording.frame(len(recording) - 1), recording.trail(len(recording) - 1), recording.meta)]
        out = []
        for recording in self.recordings:
            t = min(self.time, len(recording) - 1)
            out.append((recording.frame(t), recording.trail(t), recording.meta))
        return out

    # ------------------------------------------------------------------ playback

    def play(self) -> None:
        with self.lock:
            self.playing = True
            self.panel.refresh()

    def pause(self) -> None:
        with self.lock:
            self.playing = False
            self.panel.refresh()

    def step(self) -> bool:
        """One step (live: the world; replay: the next frame). False at the end of the episode."""
        with self.lock:
            if self.live:
                moved = self.session.step()
            else:
                moved = self.time < self.length - 1
                self.time = min(self.time + 1, self.length - 1)
            self.redraw()
            return moved

    def set_speed(self, speed: float) -> None:
        if not 0 < speed < math.inf:
            raise ValueError(f"speed must be a finite number > 0 (x real time), got {speed}")
        with self.lock:
            self.speed = float(speed)

    def seek(self, t: int) -> None:
        """Show replayed frame ``t`` (clamped to the recordings)."""
        with self.lock:
            if self.live:
                raise RuntimeError("seek needs a replay: load a recording first")
            self.time = int(np.clip(t, 0, self.length - 1))
            self.redraw()

    def tick(self) -> bool:
        """If playing, advance one step (pausing at the end). Returns whether it advanced."""
        with self.lock:
            if not self.playing:
                return False
            moved = self.step()
            if not moved:
                self.pause()
            return moved

    def run(self, max_ticks: int | None = None, stop: threading.Event | None = None) -> None:
        """Tick at ``speed`` x real time until ``max_ticks`` ticks or ``stop`` is set (forever when
        both are None: the command-line viewer)."""
        ticks = 0
        while (max_ticks is None or ticks < max_ticks) and not (stop is not None and stop.is_set()):
            self.tick()
            ticks += 1
            time.sleep(self.session.world.config.dt / self.speed)

    # ------------------------------------------------------------------ live episode

    def reset(self, seed: int | None = None) -> None:
        """Back to live, a new episode from ``seed`` (None: the current one)."""
        with self.lock:
            self.session.reset(seed)
            self._go_live(f"reset, seed {self.session.seed}")

    def swap_pedestrians(self, policy: str | None = None, num: int | None = None, preset: str | None = None) -> None:
        """Back to live with a swapped crowd (see :meth:`Session.swap_pedestrians`): ``policy`` one
        the access offers, ``num`` in 0..MAX_PEDESTRIANS, ``preset`` a registered one."""
        if policy is not None:
            self.access.pedestrian_policy(policy)
        if num is not None and not 0 <= num <= MAX_PEDESTRIANS:
            raise ValueError(f"pedestrian count must be in 0..{MAX_PEDESTRIANS} in the viewer, got {num}")
        if preset is not None:
            self.access.preset(preset)
        with self.lock:
            self.session.swap_pedestrians(policy=policy, num=num, preset=preset)
            cfg = self.session.world.config.pedestrians
            self._go_live(f"{cfg.num} {cfg.policy} pedestrians")

    def set_controller(self, name: str) -> None:
        """Back to live with the robots driven by ``name`` (one the access offers); on a bad name the
        old controller stays (and the panel reports the error)."""
        with self.lock:
            self.session.set_controller(self.access.controller(name))
            self._go_live(f"controller {display_name(name)}")

    def set_overlay(self, name: str, visible: bool) -> None:
        if name not in OVERLAYS:
            raise ValueError(f"overlay must be one of {OVERLAYS}, got {name!r}")
        with self.lock:
            self.overlays[name] = bool(visible)
            self.redraw()

    # ------------------------------------------------------------------ recordings

    def save(self, name: str, overwrite: bool = False) -> str:
        """Write the live episode so far to the file ``name`` in the access's folder (``.npz``
        appended if missing) and return its path; an existing file is kept unless ``overwrite``,
        which the access must allow."""
        path = self.access.save_path(name)
        if overwrite and not self.access.overwrite:
            raise Refused("replacing a recording needs --overwrite on the viewer's command line")
        with self.lock:
            save_recording(self.session.recording(), path, overwrite=overwrite)
            self.message = f"saved {len(self.session.frames)} frames to {path}"
            self.panel.refresh()
            return path

    def replay(self, *names: str) -> None:
        """Replay one recording, or two side by side: names the access offers (its folder's file
        names, the command line's paths)."""
        self.show_recordings([load_recording(self.access.replay_path(name)) for name in names])

    def compare_controllers(self, first: str, second: str) -> None:
        """Play one episode of each controller (ones the access offers) on the live world's crowd
        and seed, then replay both side by side."""
        first, second = self.access.controller(first), self.access.controller(second)
        with self.lock:
            options, seed = self.session.world_options, self.session.seed
            self.show_recordings([Session(name, seed=seed, **options).run_episode() for name in (first, second)])

    def show_recordings(self, recordings: list[Recording]) -> None:
        if not 1 <= len(recordings) <= 2:
            raise ValueError(f"replay shows one or two recordings, got {len(recordings)}")
        with self.lock:
            self.recordings, self.time, self.playing = list(recordings), 0, False
            self.message = "replay: " + " | ".join(
                f"{display_name(r.meta['controller'])} (seed {r.meta['seed']}, {len(r)} frames)" for r in recordings
            )
            self._layout([f"{display_name(r.meta['controller'])} · seed {r.meta['seed']}" for r in recordings])

    def go_live(self) -> None:
        with self.lock:
            self._go_live("live")

    # ------------------------------------------------------------------ drawing

    def redraw(self) -> None:
        with self.lock, self.server.atomic():
            for view, (frame, trail, meta) in zip(self.views, self.shown(), strict=True):
                view.draw(frame, trail, meta, self.overlays, goal_radius=meta["goal_radius"])
            self.panel.refresh()

    def _go_live(self, message: str) -> None:
        self.message = message
        if self.recordings:
            self.recordings = []
            self._layout([None])
        else:
            self.redraw()

    def _layout(self, titles: list[str | None]) -> None:
        """One scene view per shown world, side by side along x, and a camera that fits them."""
        for view in self.views:
            view.remove()
        arena = self.session.view_size
        if self.recordings:  # recordings made before view_size was recorded show their arena
            arena = max(r.meta.get("view_size", r.meta["arena_size"]) for r in self.recordings)
        spacing = arena + WORLD_GAP
        xs = [(i - (len(titles) - 1) / 2) * spacing for i in range(len(titles))]
        self.views = [
            SceneView(self.server.scene, f"world_{i}", arena, (x, 0.0), title)
            for i, (x, title) in enumerate(zip(xs, titles, strict=True))
        ]
        position, look_at = top_down_camera(spacing * (len(titles) - 1) + arena, arena)
        initial = self.server.initial_camera
        # the scene's up (+z) is the viewing direction here, so the screen's up is +y
        initial.fov, initial.position, initial.look_at, initial.up = CAMERA_FOV, position, look_at, (0.0, 1.0, 0.0)
        for client in self.server.get_clients().values():
            camera = client.camera
            camera.fov, camera.position, camera.look_at = CAMERA_FOV, position, look_at
            camera.up_direction = (0.0, 1.0, 0.0)
        self.redraw()
