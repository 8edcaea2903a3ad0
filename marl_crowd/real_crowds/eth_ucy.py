"""The ETH and UCY pedestrian data sets: their text format, their files and the five standard scenes.

The files ship with the package (``marl_crowd/data/eth_ucy/``, gzip-compressed, with their
attribution in ``README.md`` there): the eight files of the ETH (BIWI Walking Pedestrians,
Pellegrini et al., ICCV 2009) and UCY (Crowds by Example, Lerner et al., Eurographics 2007) data
sets as the trajectory-prediction community distributes them (Trajectron++'s ``all_data``).

Format: one observation per line, tab-separated ``frame  pedestrian_id  x  y``; x, y in metres in
the scene's own frame; frames numbered in steps of :data:`FRAME_STEP`, one step
:data:`OBSERVATION_PERIOD` = 0.4 s (2.5 Hz), so one frame number is :data:`FRAME_PERIOD` = 0.04 s.
A pedestrian's rows are consecutive frames; a position between two of its frames is the linear
interpolation of the two (:meth:`Trajectory.positions_at`), and a pedestrian exists only between its
first and last frame (no extrapolation).

The scenes (:data:`SCENES`) are the leave-one-out protocol's five, with the files the prediction
literature (Social-GAN, Trajectron++: their ``univ/test`` split) tests on: ``univ`` is
``students001`` and ``students003``, two recordings of the same campus. ``crowds_zara03`` and
``uni_examples`` belong to no test scene (that protocol trains on them); :func:`load_file` reads them.

This module reads numpy only: the world's sampling of a scene at its time step is
:mod:`marl_crowd.real_crowds.replay`.
"""

from __future__ import annotations

import functools
import gzip
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

#: The frame numbers between two observations of a pedestrian.
FRAME_STEP = 10
#: Seconds between two observations (2.5 Hz).
OBSERVATION_PERIOD = 0.4
#: Seconds per frame number.
FRAME_PERIOD = OBSERVATION_PERIOD / FRAME_STEP

#: The shipped files, by name (``marl_crowd/data/eth_ucy/<name>.txt.gz``).
FILES = (
    "biwi_eth",
    "biwi_hotel",
    "crowds_zara01",
    "crowds_zara02",
    "crowds_zara03",
    "students001",
    "students003",
    "uni_examples",
)

#: The five standard scenes and their recordings (files).
SCENES: dict[str, tuple[str, ...]] = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",),
    "zara2": ("crowds_zara02",),
}

# Times are multiples of 0.04 s computed in float64; this absorbs their rounding when a time is
# compared with a pedestrian's first and last frame.
TIME_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Trajectory:
    """One pedestrian's recorded walk.

    Attributes:
        id: the pedestrian's id in its file.
        times: (T,) float64 seconds since its recording's first frame, increasing.
        positions: (T, 2) float64 metres.
    """

    id: int
    times: np.ndarray
    positions: np.ndarray

    @property
    def start(self) -> float:
        """Seconds: the first observation."""
        return float(self.times[0])

    @property
    def end(self) -> float:
        """Seconds: the last observation."""
        return float(self.times[-1])

    @property
    def duration(self) -> float:
        """Seconds from the first observation to the last."""
        return self.end - self.start

    def present_at(self, times: np.ndarray) -> np.ndarray:
        """(M,) bool: whether the pedestrian exists at ``times`` (M,) s, its first to its last frame."""
        times = np.asarray(times, dtype=np.float64)
        return (times >= self.start - TIME_TOLERANCE) & (times <= self.end + TIME_TOLERANCE)

    def positions_at(self, times: np.ndarray) -> np.ndarray:
        """(M, 2) metres at ``times`` (M,) s, each between the first and the last frame: the linear
        interpolation of the two observations around it (the observation itself at its frame)."""
        times = np.asarray(times, dtype=np.float64)
        if not bool(self.present_at(times).all()):
            raise ValueError(
                f"pedestrian {self.id} is recorded from {self.start:.2f} s to {self.end:.2f} s only; "
                f"asked at {times.min():.2f} .. {times.max():.2f} s (no extrapolation)"
            )
        clipped = times.clip(self.start, self.end)
        return np.stack([np.interp(clipped, self.times, self.positions[:, k]) for k in range(2)], axis=-1)

    def velocities_at(self, times: np.ndarray) -> np.ndarray:
        """(M, 2) m/s at ``times`` (M,) s: the finite difference of the two observations whose
        interval holds the time (the later one's at a frame; the last interval's at the last frame;
        zero for a pedestrian observed once)."""
        times = np.asarray(times, dtype=np.float64)
        if len(self.times) < 2:
            return np.zeros((len(times), 2))
        interval = np.searchsorted(self.times, times + TIME_TOLERANCE, side="right") - 1
        interval = interval.clip(0, len(self.times) - 2)
        step = self.positions[interval + 1] - self.positions[interval]
        return step / (self.times[interval + 1] - self.times[interval])[:, None]


@dataclass(frozen=True)
class Recording:
    """One file: its pedestrians' trajectories, in order of their first frame (then id).

    Attributes:
        name: the file's name (a name of :data:`FILES`, or the path it was read from).
        first_frame: the file's first frame number; times count from it.
        trajectories: one per pedestrian id.
    """

    name: str
    first_frame: int
    trajectories: tuple[Trajectory, ...]

    @property
    def span(self) -> float:
        """Seconds from the file's first frame to its last."""
        return max(t.end for t in self.trajectories)

    @property
    def points(self) -> np.ndarray:
        """(M, 2) metres: every observation of the file."""
        return np.concatenate([t.positions for t in self.trajectories])

    @property
    def extent(self) -> np.ndarray:
        """(2, 2) metres: the observations' bounding box, ``[[x_min, y_min], [x_max, y_max]]``."""
        points = self.points
        return np.stack([points.min(axis=0), points.max(axis=0)])

    @property
    def max_present(self) -> int:
        """The most pedestrians that exist at the same time (first to last frame, both included)."""
        starts = np.sort([t.start for t in self.trajectories])
        ends = np.sort([t.end for t in self.trajectories])
        # at the time of each start: the pedestrians started so far minus those ended before it
        started = np.arange(1, len(starts) + 1)
        ended = np.searchsorted(ends, starts - TIME_TOLERANCE, side="left")
        return int((started - ended).max())


@dataclass(frozen=True)
class Scene:
    """A standard scene (:data:`SCENES`): its recordings, each its own timeline."""

    name: str
    recordings: tuple[Recording, ...]

    @property
    def extent(self) -> np.ndarray:
        """(2, 2) metres: the bounding box of every observation of the scene."""
        boxes = np.stack([r.extent for r in self.recordings])
        return np.stack([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)])

    @property
    def span(self) -> float:
        """Seconds recorded, summed over the recordings."""
        return sum(r.span for r in self.recordings)

    @property
    def max_present(self) -> int:
        """The most pedestrians that exist at the same time in one recording."""
        return max(r.max_present for r in self.recordings)


def parse(text: str, source: str) -> Recording:
    """The recording in ``text`` (the format above); ``source`` names it in errors.

    Raises:
        ValueError naming ``source`` and the line number (from 1) of a line that is not four
        numbers ``frame id x y`` (integer frame and id, finite x and y), of a pedestrian seen twice
        in one frame, and of a file with no observation.
    """
    rows: list[tuple[int, int, float, float]] = []
    line_numbers: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            if len(fields) != 4:
                raise ValueError(f"{len(fields)} fields")
            frame, pedestrian, x, y = (float(v) for v in fields)
            if not (frame.is_integer() and pedestrian.is_integer()):
                raise ValueError("a frame or id that is not an integer")
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError("a position that is not finite")
        except ValueError as error:
            raise ValueError(
                f"{source}, line {number}: expected 'frame id x y' (tab-separated: integer frame and id, "
                f"x and y in metres), got {line.strip()!r} ({error})"
            ) from None
        rows.append((int(frame), int(pedestrian), x, y))
        line_numbers.append(number)
    if not rows:
        raise ValueError(f"{source}: no observation (expected lines 'frame id x y')")
    data = np.array(rows, dtype=np.float64)
    frames, ids = data[:, 0].astype(np.int64), data[:, 1].astype(np.int64)
    first_frame = int(frames.min())
    order = np.lexsort((frames, ids))  # by id, then frame
    trajectories = []
    for pedestrian in np.unique(ids):
        rows_of = order[ids[order] == pedestrian]
        own_frames = frames[rows_of]
        repeated = np.nonzero(np.diff(own_frames) == 0)[0]
        if repeated.size:
            line = max(line_numbers[rows_of[repeated[0]]], line_numbers[rows_of[repeated[0] + 1]])
            raise ValueError(
                f"{source}, line {line}: pedestrian {pedestrian} is already observed in frame {own_frames[repeated[0]]}"
            )
        times = (own_frames - first_frame) * FRAME_PERIOD
        trajectories.append(Trajectory(int(pedestrian), times, data[rows_of, 2:4]))
    trajectories.sort(key=lambda t: (t.start, t.id))
    return Recording(source, first_frame, tuple(trajectories))


@functools.cache
def load_file(name: str) -> Recording:
    """The shipped file ``name`` (one of :data:`FILES`), parsed (once per process)."""
    if name not in FILES:
        raise ValueError(f"unknown ETH/UCY file {name!r}; the files: {list(FILES)}")
    with (resources.files("marl_crowd") / "data" / "eth_ucy" / f"{name}.txt.gz").open("rb") as raw:
        text = gzip.decompress(raw.read()).decode("ascii")
    return parse(text, f"{name}.txt")


def load_scene(name: str, centre: bool = False) -> Scene:
    """The standard scene ``name`` (one of :data:`SCENES`: eth, hotel, univ, zara1, zara2), in the
    data's own frame or, with ``centre``, shifted so that the centre of its extent is the origin."""
    if name not in SCENES:
        raise ValueError(f"unknown ETH/UCY scene {name!r}; the scenes: {list(SCENES)}")
    scene = Scene(name, tuple(load_file(file) for file in SCENES[name]))
    return shifted(scene, -scene.extent.mean(axis=0)) if centre else scene


def shifted(scene: Scene, offset: np.ndarray) -> Scene:
    """``scene`` with every position moved by ``offset`` (2,) metres; times and ids unchanged."""
    return Scene(
        scene.name,
        tuple(
            Recording(
                recording.name,
                recording.first_frame,
                tuple(Trajectory(t.id, t.times, t.positions + offset) for t in recording.trajectories),
            )
            for recording in scene.recordings
        ),
    )
