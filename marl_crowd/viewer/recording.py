"""Episodes as data: one :class:`Frame` per time step, a :class:`Recording` per episode, and its file.

A frame holds the state of one world at step ``t`` together with what the robot controller did
*from* that state (its action and, for controllers with a safety layer, the layer's pass), so the
drawn safety radius and GMM predictions belong to the drawn positions.

File format: a ``.npz`` (``numpy.savez_compressed``, no pickles) with ``format`` =
``"marl_crowd.episode"``, ``version`` = 1, ``meta`` (a JSON string: seed, controller, flat world
options, dt, arena size, robots, GMM, static segments) and one array per :data:`FRAME_FIELDS`
entry, stacked over the T frames.

A recording is untrusted input: the loader reads no pickle, and checks what the viewer draws from
the meta beyond the frames (the segments: :func:`recorded_segments`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from marl_crowd.policies.files import temporary_path

FORMAT_NAME = "marl_crowd.episode"
FORMAT_VERSION = 1

#: Robot episode status per frame (``Frame.status``).
RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3
#: Most static segments a recording may hold (a scenario has tens; the bound keeps a crafted file's
#: walls cheap to draw).
MAX_SEGMENTS = 4096
#: Largest |coordinate| m of a recorded segment (a world is tens of metres across).
MAX_COORDINATE = 1e4


@dataclass
class Frame:
    """World ``t`` of an episode (N agents, robots first; R robots; K observed obstacle slots).

    State: ``positions``, ``velocities`` (N, 2) m, m/s; ``headings`` (N,) rad; ``goals`` (N, 2) m;
    ``radii`` (N,) m; ``present`` (N,) bool; ``status`` (R,) int8 (RUNNING/SUCCESS/COLLISION/TIMEOUT);
    ``clearance`` (R,) m to the nearest other disc (inf when alone).
    Controller: ``observations`` (R, D) robot observations; ``actions`` (R, 2) the controls it
    returned; its safety layer's ``u_nom``, ``u_safe`` (R, 2), ``beta``, ``delta_r`` (R, K) (NaN
    where the controller has no such quantity) and ``infeasible`` (R,) bool.
    """

    positions: np.ndarray
    velocities: np.ndarray
    headings: np.ndarray
    goals: np.ndarray
    radii: np.ndarray
    present: np.ndarray
    status: np.ndarray
    clearance: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    u_nom: np.ndarray
    u_safe: np.ndarray
    beta: np.ndarray
    delta_r: np.ndarray
    infeasible: np.ndarray


FRAME_FIELDS = tuple(f.name for f in fields(Frame))


@dataclass
class Recording:
    """An episode: ``arrays[name]`` is the (T, ...) stack of :class:`Frame` field ``name``;
    ``meta`` says how it was made (``seed``, ``controller``, ``world`` flat options, ``dt``,
    ``arena_size``, ``view_size`` (the drawn square, m), ``num_robots``, ``gmm`` = weights/stds/
    lateral_ratio of the pedestrians' motion noise, ``robot_gmm`` the same of the model the safety
    layers give other robots and ``robot_slots`` = [start, stop) of the observation slots that hold
    them; recordings made before the last two have no robot slots), ``segments`` = the world's
    static segments, fixed for the episode, as S lists ``[[x0, y0], [x1, y1]]`` m (recordings made
    before it have none: open space)."""

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]

    @classmethod
    def from_frames(cls, frames: list[Frame], meta: dict[str, Any]) -> Recording:
        if not frames:
            raise ValueError("a recording needs at least one frame")
        return cls({name: np.stack([getattr(f, name) for f in frames]) for name in FRAME_FIELDS}, dict(meta))

    def __len__(self) -> int:
        return len(self.arrays["positions"])

    def frame(self, t: int) -> Frame:
        """Frame ``t`` (0 <= t < len)."""
        if not 0 <= t < len(self):
            raise IndexError(f"frame {t} out of range: the recording has {len(self)} frames")
        return Frame(**{name: self.arrays[name][t] for name in FRAME_FIELDS})

    def trail(self, t: int) -> np.ndarray:
        """(t + 1, N, 2) positions m of frames 0..t (the trajectories drawn up to ``t``)."""
        return self.arrays["positions"][: t + 1]

    @property
    def segments(self) -> np.ndarray:
        """(S, 2, 2) float32 m: the world's static segments (S = 0 in open space)."""
        return recorded_segments(self.meta)


def recorded_segments(meta: dict[str, Any], source: str = "the recording") -> np.ndarray:
    """(S, 2, 2) float32 m from ``meta["segments"]`` (absent: S = 0); ``source`` names the
    recording in the error (ValueError) a malformed entry raises: not a list of at most
    :data:`MAX_SEGMENTS` ``[[x0, y0], [x1, y1]]`` of numbers, finite and within
    +/- :data:`MAX_COORDINATE` m."""
    value = meta.get("segments", [])
    field = f"{source}'s meta['segments']"
    if not isinstance(value, list):
        raise ValueError(f"{field} must be a list of segments [[x0, y0], [x1, y1]] m, got {type(value).__name__}")
    if len(value) > MAX_SEGMENTS:
        raise ValueError(f"{field} holds {len(value)} segments, at most {MAX_SEGMENTS} are allowed")
    for s, segment in enumerate(value):
        if not _is_segment(segment):
            raise ValueError(
                f"{field}[{s}] must be [[x0, y0], [x1, y1]]: numbers, finite and within +/-{MAX_COORDINATE:g} m; "
                f"got {str(segment)[:80]}"
            )
    return np.array(value, dtype=np.float32).reshape(-1, 2, 2)


def _is_segment(segment: Any) -> bool:
    """Whether ``segment`` is ``[[x0, y0], [x1, y1]]`` of finite numbers within +/- MAX_COORDINATE."""

    def coordinate(x: Any) -> bool:
        # a bool is an int to Python, not a coordinate; NaN and infinities fail the comparison
        return type(x) in (int, float) and abs(x) <= MAX_COORDINATE

    return (
        isinstance(segment, list)
        and len(segment) == 2
        and all(isinstance(p, list) and len(p) == 2 and all(map(coordinate, p)) for p in segment)
    )


def check_destination(path: str, overwrite: bool = False) -> None:
    """Raise now, before an episode is played for it, when ``path`` cannot take a recording: it
    exists (unless ``overwrite``) or is a folder, a parent is a file, or the folder is not writable
    (a probe file is created and removed in it, or in the nearest folder that exists: the missing
    ones are made only when the recording is saved, so a command refused later leaves none)."""
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a folder, not a recording file")
    if os.path.lexists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) or choose another file")
    folder = os.path.dirname(os.path.abspath(path))
    blocking = folder
    while not os.path.exists(blocking):
        blocking = os.path.dirname(blocking)
    if not os.path.isdir(blocking):
        raise NotADirectoryError(f"cannot write {path}: {blocking} is a file, not a folder")
    probe = os.path.join(blocking, os.path.basename(temporary_path(path)))
    try:
        open(probe, "wb").close()
        os.remove(probe)
    except OSError as error:
        raise OSError(f"could not write {path}: {os.strerror(error.errno) if error.errno else error}") from None


def save_recording(recording: Recording, path: str, overwrite: bool = False) -> str:
    """Write ``recording`` to ``path`` (exactly that name); refuse to replace a file unless ``overwrite``.

    The file appears whole or not at all: it is written to a temporary beside it, then renamed over
    ``path`` (``overwrite``; a symlink at ``path`` is replaced, not followed) or hard-linked to it
    (otherwise: the link fails if a file appeared meanwhile, so nothing is ever replaced)."""
    check_destination(path, overwrite)
    temporary = temporary_path(path)
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(temporary, "wb") as f:
            np.savez_compressed(
                f,
                format=np.array(FORMAT_NAME),
                version=np.array(FORMAT_VERSION),
                meta=np.array(json.dumps(recording.meta)),
                **recording.arrays,  # type: ignore[arg-type]  # array names, never savez's allow_pickle
            )
        (os.replace if overwrite else os.link)(temporary, path)
    except FileExistsError:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) or choose another file") from None
    except OSError as error:
        raise OSError(f"could not write {path}: {os.strerror(error.errno) if error.errno else error}") from None
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)
    return path


def load_recording(path: str) -> Recording:
    """Read a file written by :func:`save_recording`; errors (ValueError) name what is wrong with it.
    Only the recorded fields are read, never a pickle."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no recording at {path}")
    not_one = f"{path} is not a marl_crowd episode recording"
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        raise ValueError(f"{not_one} (not a .npz archive)") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{not_one} (a .npy array, not a .npz archive)")
    with data:  # read only what a recording holds (a foreign archive's other arrays may be huge)
        try:
            stored = {name: data[name] for name in ("format", "version", "meta", *FRAME_FIELDS) if name in data.files}
            meta = json.loads(str(stored["meta"])) if "meta" in stored else None
        except (OSError, EOFError, zipfile.BadZipFile, ValueError) as error:  # a truncated or tampered archive
            raise ValueError(f"{path} is a damaged recording ({type(error).__name__}: {error})") from None
    if "format" not in stored or str(stored["format"]) != FORMAT_NAME:
        raise ValueError(f"{not_one} (its format is not {FORMAT_NAME!r})")
    version = stored.get("version")
    if version is None or version.shape != () or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
        raise ValueError(f"{path} has recording version {version}, this code reads {FORMAT_VERSION}")
    missing = sorted({*FRAME_FIELDS, "meta"} - set(stored))
    if missing:
        raise ValueError(f"{path} lacks the recorded field(s) {missing}")
    if not isinstance(meta, dict):
        raise ValueError(f"{path} is a damaged recording (its meta is not a JSON object)")
    recorded_segments(meta, path)
    return Recording({name: stored[name] for name in FRAME_FIELDS}, meta)
