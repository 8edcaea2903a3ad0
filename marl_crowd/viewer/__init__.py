"""The viser web viewer: watch a live crowd world, replay and compare recorded episodes.

* :class:`Session` -- one world (batch of one) stepped by a robot controller, frame by frame;
* :class:`ViewerApp` -- the viewer's state and actions on a viser server (the GUI calls them);
* :func:`save_recording` / :func:`load_recording` -- episodes as ``.npz`` files.

``scripts/view.py`` starts it from the command line.
"""

from marl_crowd.viewer.app import ViewerApp
from marl_crowd.viewer.recording import Frame, Recording, load_recording, save_recording
from marl_crowd.viewer.session import Session

__all__ = ["Frame", "Recording", "Session", "ViewerApp", "load_recording", "save_recording"]
