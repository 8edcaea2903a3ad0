"""What the viewer's browser may ask for: only what the command line that started it allowed.

viser has no authentication, accepts any ``Origin`` and does not check what a client sends: a
program that reaches the port can give any widget any value (a dropdown's value need not be one of
its options, a hidden or disabled checkbox can still be ticked). So the panel's widgets are only a
convenience; :class:`ViewerApp` checks every request against a :class:`ViewerAccess` *before*
touching a file, and a request outside it is :class:`Refused` with one message that says nothing
about the file system:

* controllers: the registered names (:data:`marl_crowd.CONTROLLERS`), the ``--controller`` and each
  ``--offer`` of the command line (the only way to an import path ``module:attr``), and the policy
  files (``*.pt``) found under ``--policy-dir`` when the viewer started;
* pedestrians: the registered pedestrian policies and the command line's own;
* recordings: saved only into ``--out-dir``, under a plain file name (letters, digits, ``.``, ``_``,
  ``-``, no folder, not starting with a dot), never over an existing file unless the command line
  said ``--overwrite``; replayed only from that folder or from the command line's ``--replay``.

:func:`check_address` refuses a host other than loopback unless the command line allows it.
"""

from __future__ import annotations

import dataclasses
import errno
import ipaddress
import os
import re
import socket
from collections.abc import Iterable
from typing import Any

from marl_crowd.controllers import CONTROLLERS
from marl_crowd.pedestrians import PEDESTRIAN_POLICIES
from marl_crowd.presets import PRESETS

DEFAULT_OUT_DIR = os.path.join("results", "viewer")
RECORDING_SUFFIX = ".npz"
RECORDING_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
CHECKPOINT_NAME = re.compile(r"model_\d+\.pt")  # rsl-rl's training checkpoints, not exported policies
MAX_PEDESTRIANS = 1000  # a count from the browser sizes the world's tensors: cap what one click can allocate


class Refused(ValueError):
    """A request from the viewer's panel outside what its command line allowed."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"refused: {reason}")


def unique(names: Iterable[str]) -> tuple[str, ...]:
    """``names`` without repeats, in order."""
    return tuple(dict.fromkeys(names))


def policy_files(folder: str) -> list[str]:
    """The ``*.pt`` files under ``folder`` (recursively, symlinked folders not followed), sorted,
    without rsl-rl's ``model_<it>.pt`` training checkpoints."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"--policy-dir {folder}: no such folder")
    found = []
    for root, folders, files in os.walk(folder):
        folders.sort()
        found += [
            os.path.join(root, name)
            for name in sorted(files)
            if name.endswith(".pt") and not CHECKPOINT_NAME.fullmatch(name)
        ]
    return found


@dataclasses.dataclass(frozen=True)
class ViewerAccess:
    """What a viewer's panel may choose from (see the module docstring); build it with :meth:`build`."""

    controllers: tuple[str, ...]
    pedestrian_policies: tuple[str, ...]
    out_dir: str = DEFAULT_OUT_DIR
    replays: tuple[str, ...] = ()
    overwrite: bool = False

    @classmethod
    def build(
        cls,
        controller: str,
        pedestrian_policy: object = None,
        offer: Iterable[str] = (),
        policy_dir: str | None = None,
        out_dir: str = DEFAULT_OUT_DIR,
        replays: Iterable[str] = (),
        overwrite: bool = False,
    ) -> ViewerAccess:
        """The registered controllers, ``controller`` (the live one), ``offer`` and the policy files
        under ``policy_dir``; the registered pedestrian policies and ``pedestrian_policy`` (the
        world's own, when it is a name or a checkpoint path); recordings in ``out_dir`` and ``replays``."""
        if os.path.exists(out_dir) and not os.path.isdir(out_dir):
            raise NotADirectoryError(f"--out-dir {out_dir} is a file, not a folder")
        files = policy_files(policy_dir) if policy_dir is not None else []
        own = [pedestrian_policy] if isinstance(pedestrian_policy, str) else []
        return cls(
            controllers=unique([*CONTROLLERS, controller, *offer, *files]),
            pedestrian_policies=unique([*PEDESTRIAN_POLICIES, *own]),
            out_dir=out_dir,
            replays=unique(replays),
            overwrite=overwrite,
        )

    def controller(self, name: object) -> str:
        if name not in self.controllers:
            raise Refused(
                f"{_quoted(name)} is not a controller this viewer offers (its command line sets them: "
                "--controller, --offer, --policy-dir)"
            )
        return str(name)

    def pedestrian_policy(self, name: object) -> str:
        if name not in self.pedestrian_policies:
            raise Refused(
                f"{_quoted(name)} is not a pedestrian policy this viewer offers: {', '.join(self.pedestrian_policies)}"
            )
        return str(name)

    @staticmethod
    def preset(name: object) -> str:
        if name not in PRESETS:
            raise Refused(f"{_quoted(name)} is not a preset: {', '.join(PRESETS)}")
        return str(name)

    def save_path(self, name: str) -> str:
        """Where the recording ``name`` is saved: ``out_dir/name`` (``.npz`` appended if missing)."""
        name = name.strip()
        if not RECORDING_NAME.fullmatch(name):
            raise Refused(
                f"{_quoted(name)} is not a recording name: use up to 100 letters, digits, '.', '_' or "
                f"'-', starting with a letter or digit (no folders: recordings go to {self.out_dir})"
            )
        if not name.endswith(RECORDING_SUFFIX):
            name += RECORDING_SUFFIX
        return os.path.join(self.out_dir, name)

    def saved(self) -> list[str]:
        """The recordings in ``out_dir`` (file names), sorted."""
        try:
            names = os.listdir(self.out_dir)
        except OSError:  # not made yet (nothing saved), or unreadable: nothing to offer
            return []
        return sorted(
            name
            for name in names
            if RECORDING_NAME.fullmatch(name)
            and name.endswith(RECORDING_SUFFIX)
            and os.path.isfile(os.path.join(self.out_dir, name))
        )

    def recordings(self) -> list[str]:
        """What the panel may replay: the command line's recordings, then those in ``out_dir``."""
        return list(unique([*self.replays, *self.saved()]))

    def replay_path(self, name: object) -> str:
        if name in self.replays:
            return str(name)
        if isinstance(name, str) and name in self.saved():
            return os.path.join(self.out_dir, name)
        raise Refused(
            f"{_quoted(name)} is not a recording this viewer offers (those in {self.out_dir} and the "
            "command line's --replay)"
        )


def _quoted(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 160 else f"{text[:157]}..."  # a huge value from a client stays one line


def accept_values_only(server: Any) -> bool:
    """Make ``server`` (a ``viser.ViserServer``) drop a client's widget update that sets anything but
    the widget's value, as its browser client only does: viser applies any attribute a client names,
    so one message could empty a widget's callback list (silencing the panel for everyone) or break
    it. Returns False, changing nothing, where this viser's internals differ (the app's checks of
    every value still hold) or when already done."""
    from viser._messages import GuiUpdateMessage

    gui = server.gui
    interface, apply = getattr(gui, "_websock_interface", None), getattr(gui, "_handle_gui_updates", None)
    if interface is None or apply is None:
        return False
    try:
        interface.unregister_handler(GuiUpdateMessage, apply)
    except (AssertionError, ValueError):  # not registered as in viser 1.x, or replaced by an earlier call
        return False

    async def values_only(client_id: int, message: GuiUpdateMessage) -> None:
        if set(message.updates) == {"value"}:
            await apply(client_id, message)

    interface.register_handler(GuiUpdateMessage, values_only)
    return True


def check_address(host: str, port: int, allow_remote: bool = False) -> bool:
    """Check that the viewer can listen on ``host``:``port`` before viser tries (viser retries taken
    ports and hangs on an impossible one); True when ``host`` is reachable from other machines.

    Raises ValueError naming ``--host`` / ``--port``: a port outside 0..65535, a host that does not
    resolve or is not this machine's, a port in use, a host other than loopback without ``allow_remote``."""
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be an integer in 0..65535 (0: a free port), got {port}")
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as error:
        raise ValueError(f"--host {host!r} does not resolve to an address ({error})") from None
    remote = not all(ipaddress.ip_address(str(address[4][0]).split("%")[0]).is_loopback for address in addresses)
    if remote and not allow_remote:
        raise ValueError(
            f"--host {host} is not a loopback address: anyone who can reach it could watch and steer the "
            "viewer (viser has no password); pass --allow-remote to listen there anyway"
        )
    for family, kind, protocol, _, address in addresses:
        with socket.socket(family, kind, protocol) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will: TIME_WAIT is free
            try:
                probe.bind(address)
            except OSError as error:
                if error.errno == errno.EADDRINUSE:
                    raise ValueError(f"--port {port} is in use on {host}; choose another or 0 (a free port)") from None
                raise ValueError(
                    f"--host {host}: cannot listen on {address[0]} port {port} "
                    f"({os.strerror(error.errno) if error.errno else error})"
                ) from None
    return remote
