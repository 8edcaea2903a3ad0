"""The viewer can be driven only within what its command line allowed, and its command line's
mistakes are one line each.

viser has no authentication and does not check the values a client sends, so these tests drive a
viewer started by ``scripts/view.py`` with a plain websocket client speaking viser's protocol (the
msgpack-encoded ``GuiUpdateMessage`` its browser client sends), no browser: what anyone who reaches
the port could run. The widget ids it sends to are read from the app here; a real client learns them
from the messages the server sends every client.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

viser = pytest.importorskip("viser")
msgpack = pytest.importorskip("msgspec.msgpack")

from marl_crowd.viewer import Session, load_recording, save_recording  # noqa: E402
from marl_crowd.viewer.access import Refused, ViewerAccess, check_address  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class RawClient:
    """A websocket client of a viser server that sends widget updates as viser's browser client does."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect  # a dependency of viser

        self.socket = connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30
        )
        # read (and drop) what the server sends, so that its sends never wait on a full socket
        self.reader = threading.Thread(target=self._drain, daemon=True)
        self.reader.start()
        # viser counts a client as connected (and runs GUI callbacks for it) after its first camera pose
        self.send(
            {
                "type": "ViewerCameraMessage",
                "wxyz": (1.0, 0.0, 0.0, 0.0),
                "position": (0.0, 0.0, 10.0),
                "fov": 0.5,
                "near": 0.01,
                "far": 100.0,
                "image_height": 600,
                "image_width": 800,
                "look_at": (0.0, 0.0, 0.0),
                "up_direction": (0.0, 1.0, 0.0),
            }
        )

    def send(self, message: dict) -> None:
        self.socket.send(msgpack.encode(message))

    def _drain(self) -> None:
        try:
            for _ in self.socket:
                pass
        except Exception:  # noqa: BLE001 - the connection closing ends the reader, whatever the reason
            pass

    def set(self, handle, value) -> None:
        """What the browser sends when the user changes ``handle`` (or clicks it: value True)."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def set_and_wait(self, handle, value) -> None:
        self.set(handle, value)
        wait_until(lambda: handle.value == value, f"the server to take {value!r}")

    def close(self) -> None:
        self.socket.close()
        self.reader.join(timeout=10)


def wait_until(condition, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for {what}")
        time.sleep(0.02)


def files_under(folder) -> set[str]:
    return {os.path.join(root, name) for root, _, names in os.walk(folder) for name in names}


@pytest.fixture
def viewer(tmp_path, command):
    """A viewer started by view.py's own command line, and a raw client connected to it."""
    app, _ = command("view").start(
        [
            "--controller",
            "cvar_bf_qp",
            "--max-steps",
            "30",
            "--num-pedestrians",
            "4",
            "--out-dir",
            str(tmp_path / "recordings"),
        ]
    )
    client = RawClient(app.server.get_port())
    yield app, client
    client.close()
    with app.lock:  # a callback still drawing finishes before the server goes
        app.server.stop()


def attack(app, client, steps) -> str:
    """Send ``steps`` ((handle, value), ...) and return the message the panel then shows."""
    with app.lock:
        app.message = ""
    for handle, value in steps[:-1]:
        client.set_and_wait(handle, value)
    client.set(*steps[-1])
    wait_until(lambda: app.message != "", "the panel's answer")
    with app.lock:  # the callback that answered has finished (its refresh puts refused values back)
        pass
    assert app.message in app.panel.status.content.replace("\u200b", "")
    return app.message


@pytest.fixture
def evil_pickle(tmp_path):
    """(path, marker): a .pt whose unpickling creates ``marker`` -- checked to do so here."""

    class Payload:
        def __reduce__(self):
            return open, (str(tmp_path / "marker"), "w")

    path = tmp_path / "evil.pt"
    torch.save({"format": "marl_crowd.robot_policy", "payload": Payload()}, path)
    torch.load(path, weights_only=False)  # the test's own proof that the file runs code when unpickled
    assert (tmp_path / "marker").exists()
    os.remove(tmp_path / "marker")
    return str(path), tmp_path / "marker"


def test_a_raw_client_drives_what_is_offered(viewer):
    """The client works: an offered choice goes through (so the refusals below are the viewer's)."""
    app, client = viewer
    client.set(app.panel.controller, "goal_seeking")
    wait_until(lambda: app.session.controller_name == "goal_seeking", "the controller to change")
    client.set(app.panel.step, True)
    wait_until(lambda: app.session.world.steps.item() == 1, "a step")


def test_a_raw_client_cannot_load_a_file_the_command_line_did_not_offer(viewer, evil_pickle):
    app, client = viewer
    path, marker = evil_pickle
    panel, world = app.panel, app.session.world
    for steps in (
        [(panel.controller, path)],
        [(panel.controller, path + "+sf")],
        [(panel.controller_a, path), (panel.compare_controllers, True)],
        [(panel.pedestrian_policy, path), (panel.swap, True)],
        [(panel.preset, path)],
    ):
        message = attack(app, client, steps)
        assert message.startswith("refused:") and path in message
        assert not marker.exists()
        assert app.session.controller_name == "cvar_bf_qp" and app.live and app.session.world is world
        assert world.config.pedestrians.policy == "sfm"
    wait_until(lambda: panel.controller.value == "cvar_bf_qp", "the box to show the controller in use")


def test_a_raw_client_cannot_import_a_module(viewer, tmp_path, monkeypatch):
    app, client = viewer
    marker = tmp_path / "imported"
    (tmp_path / "viewer_attack_module.py").write_text(f"open({str(marker)!r}, 'w').close()\nThing = object\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("viewer_attack_module:Thing", "viewer_attack_module:Thing+sf", "os:system"):
        message = attack(app, client, [(app.panel.controller, name)])
        assert message.startswith("refused:") and not marker.exists()
        assert "viewer_attack_module" not in sys.modules and app.session.controller_name == "cvar_bf_qp"


def test_a_raw_client_cannot_write_outside_the_folder_or_over_a_recording(viewer, tmp_path):
    app, client = viewer
    panel = app.panel
    folder = tmp_path / "recordings"
    absolute = tmp_path / "abs" / "x"
    before = files_under(tmp_path)
    for name in ("../x", "../x.npz", str(absolute), "sub/x", "..", ".hidden", "x\\..\\y", "", "a" * 200):
        message = attack(app, client, [(panel.save_name, name), (panel.save, True)])
        assert message.startswith("refused:"), name
        assert files_under(tmp_path) == before and not absolute.parent.exists()

    # a recording saved there is never replaced: the Overwrite box needs --overwrite, whatever a client sends
    assert attack(app, client, [(panel.save_name, "kept"), (panel.save, True)]).startswith("saved 1 frames")
    kept = (folder / "kept.npz").read_bytes()
    client.set(panel.step, True)
    wait_until(lambda: len(app.session.frames) == 2, "a step")
    assert "FileExistsError" in attack(app, client, [(panel.save, True)])
    assert attack(app, client, [(panel.overwrite, True), (panel.save, True)]).startswith("refused:")
    assert (folder / "kept.npz").read_bytes() == kept and os.listdir(folder) == ["kept.npz"]


def test_a_raw_client_cannot_replay_or_probe_outside_the_folder(viewer, tmp_path):
    app, client = viewer
    outside = str(tmp_path / "outside.npz")
    save_recording(Session("goal_seeking", max_steps=3).run_episode(), outside)
    answers = {}
    for path in (outside, str(tmp_path / "missing.npz"), "/etc/passwd", "../outside.npz"):
        for steps in (
            [(app.panel.replay_a, path), (app.panel.replay, True)],
            [(app.panel.replay_b, path), (app.panel.compare_files, True)],
        ):
            message = attack(app, client, steps)
            assert message.startswith("refused:") and app.live and not app.recordings
            answers[path] = message.replace(repr(path), "PATH")
    assert len(set(answers.values())) == 1  # the same answer whether the file exists or not: nothing to probe


def test_a_raw_client_can_set_only_values(viewer):
    """viser would apply any attribute a client names: an emptied callback list would leave the
    panel dead for everyone."""
    app, client = viewer
    client.send(
        {
            "type": "GuiUpdateMessage",
            "uuid": app.panel.controller._impl.uuid,
            "updates": {"update_cb": [], "value": "goal_seeking"},
        }
    )
    client.send({"type": "GuiUpdateMessage", "uuid": app.panel.step._impl.uuid, "updates": {"update_cb": []}})
    client.set(app.panel.controller, "cbf_qp")
    wait_until(lambda: app.session.controller_name == "cbf_qp", "the controller to change")
    client.set(app.panel.step, True)
    wait_until(lambda: app.session.world.steps.item() == 1, "a step")


def test_a_raw_client_cannot_allocate_a_huge_crowd(viewer):
    app, client = viewer
    world = app.session.world
    message = attack(app, client, [(app.panel.pedestrian_count, 10**7), (app.panel.swap, True)])
    assert "0..1000" in message and app.session.world is world and world.num_pedestrians == 4


def test_access_keeps_names_inside_the_folder(tmp_path):
    access = ViewerAccess.build("cvar_bf_qp", out_dir=str(tmp_path))
    assert access.save_path("run_3.v2") == os.path.join(str(tmp_path), "run_3.v2.npz")
    for name in ("../a", "a/b", "/a", ".a", "..", "a\x00b", "a b"):
        with pytest.raises(Refused):
            access.save_path(name)
    (tmp_path / "ok.npz").write_bytes(b"")
    (tmp_path / "not_a_recording.txt").write_bytes(b"")
    assert access.saved() == ["ok.npz"] and access.replay_path("ok.npz") == str(tmp_path / "ok.npz")


def test_policy_dir_offers_its_policies_not_checkpoints(tmp_path):
    for name in ("a/policy.pt", "a/model_50.pt", "b/c/other.pt", "b/notes.txt"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    access = ViewerAccess.build("cvar_bf_qp", policy_dir=str(tmp_path))
    offered = [name for name in access.controllers if name.startswith(str(tmp_path))]
    assert offered == [str(tmp_path / "a" / "policy.pt"), str(tmp_path / "b" / "c" / "other.pt")]


# ---------------------------------------------------------------------------------- command line


@pytest.fixture
def view_errors(command, capsys, monkeypatch):
    """``run(argv)`` -> the error line of view.py's main (asserting exit 2, one line and a hint,
    and that no episode was played first)."""
    main = command("view").main

    def played(self):
        raise AssertionError("an episode was played before the command line was checked")

    monkeypatch.setattr(Session, "run_episode", played)

    def run(argv: list[str]) -> str:
        capsys.readouterr()
        with pytest.raises(SystemExit) as stop:
            main(["--max-steps", "10", "--max-seconds", "0", *argv])
        err = capsys.readouterr().err
        lines = err.splitlines()
        assert stop.value.code == 2 and len(lines) == 2 and ": error: " in lines[0] and "--help" in lines[1], err
        return lines[0]

    return run


def test_view_command_line_mistakes_are_one_line(tmp_path, view_errors):
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "text.npz").write_text("not a recording")
    existing = str(tmp_path / "kept.npz")
    with open(existing, "wb") as f:
        f.write(b"mine")
    cases = {
        ("--port", "99999"): "--port must be an integer in 0..65535",
        ("--port", "-1"): "--port must be an integer in 0..65535",
        ("--host", "no-such-host.invalid"): "--host 'no-such-host.invalid' does not resolve",
        ("--host", "0.0.0.0"): "pass --allow-remote",
        ("--replay", str(tmp_path / "missing.npz")): "no recording at",
        ("--replay", str(tmp_path / "text.npz")): "is not a marl_crowd episode recording",
        ("--replay", str(tmp_path / "file")): "is not a marl_crowd episode recording",
        ("--record", existing): f"{existing} exists",
        ("--record", str(tmp_path)): "is a folder",
        ("--record", str(tmp_path / "file" / "x.npz")): f"{tmp_path / 'file'} is a file, not a folder",
        ("--out-dir", str(tmp_path / "file")): "--out-dir",
        ("--policy-dir", str(tmp_path / "nowhere")): "--policy-dir",
        ("--offer", "no_such_module_here:Thing"): "cannot import module",
        ("--max-seconds", "nan"): "--max-seconds must be a finite number >= 0",
    }
    for argv, expected in cases.items():
        assert expected in view_errors(list(argv)), argv
    assert Path(existing).read_bytes() == b"mine"


def test_a_refused_record_command_makes_no_folder(tmp_path, view_errors):
    (tmp_path / "bad.pt").write_text("not a policy")
    destination = tmp_path / "new" / "deeper" / "x.npz"
    assert "is not a readable robot policy" in view_errors(
        ["--controller", str(tmp_path / "bad.pt"), "--record", str(destination)]
    )
    assert not (tmp_path / "new").exists()


def test_view_record_where_it_cannot_write(tmp_path, view_errors):
    folder = tmp_path / "read_only"
    folder.mkdir()
    if (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("cannot mount a read-only tmpfs here (needs root)")
    try:
        assert "Read-only file system" in view_errors(["--record", str(folder / "x.npz")])
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_view_port_in_use_is_one_line(view_errors):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert f"--port {port} is in use" in view_errors(["--port", str(port)])


def test_view_impossible_port_does_not_hang():
    """viser retries the next port on an error but dies on this one in its thread, and waited forever."""
    run = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "view.py"), "--port", "99999"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MARL_CROWD_THREADS": "1"},
    )
    assert run.returncode == 2 and "error: --port must be an integer in 0..65535" in run.stderr
    assert "Traceback" not in run.stderr


def test_remote_host_needs_the_flag_and_warns(command, capsys, tmp_path):
    assert check_address("localhost", 0) is False
    with pytest.raises(ValueError, match="--allow-remote"):
        check_address("0.0.0.0", 0)
    app = command("view").main(
        ["--host", "0.0.0.0", "--allow-remote", "--max-seconds", "0.1", "--max-steps", "5", "--out-dir", str(tmp_path)]
    )
    err = capsys.readouterr().err
    assert app is not None and err.startswith("warning:") and "anyone who opens it" in err


def test_replay_from_the_command_line(tmp_path, command):
    path = save_recording(Session("goal_seeking", max_steps=4).run_episode(), str(tmp_path / "mine.npz"))
    app, _ = command("view").start(["--replay", path, "--max-steps", "4", "--out-dir", str(tmp_path / "out")])
    try:
        assert not app.live and len(app.recordings[0]) == len(load_recording(path))
        assert app.panel.replay_a.options == (path,)
        app.replay(path)  # offered: the command line named it
    finally:
        app.server.stop()
