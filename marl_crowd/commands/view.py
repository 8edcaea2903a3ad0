"""Watch, record, replay and compare crowd episodes in the browser (viser web viewer).

    python scripts/view.py                                   # live, CVaR-BF-QP robot, seed 0
    python scripts/view.py --controller run/policy.pt --play # a trained policy, playing at once
    python scripts/view.py --controller cvar_bf_qp --seed 3 --record cvar.npz   # no server: record and exit
    python scripts/view.py --replay cvar.npz policy.npz      # two recordings side by side

The server listens on localhost (a free port unless ``--port``) and prints its URL; it needs no
GPU and no internet (viser serves its own client). All world options (``--num-pedestrians 30``,
``--preset ood_orca``...) are accepted.

What the browser can choose is what this command line allows (viser has no password, and any
program that reaches the port can send what a browser would): the registered controllers,
``--controller``, each ``--offer`` and the policy files under ``--policy-dir``; recordings saved
into ``--out-dir`` only (a plain file name, never over a file unless ``--overwrite``) and replayed
from there or from ``--replay``. Listening on anything but loopback needs ``--allow-remote``:

    python scripts/view.py --policy-dir docs/reproduction/policies --offer my_pkg.controllers:Mine
    python scripts/view.py --host 0.0.0.0 --port 8080 --allow-remote   # anyone on the network can steer it
"""

from __future__ import annotations

import math
import sys
import threading

from marl_crowd.cli import USER_ERRORS, make_parser, world_options
from marl_crowd.config import world_kwargs_from_args
from marl_crowd.controllers import make_controller
from marl_crowd.evaluation import controller_world_options
from marl_crowd.policies.robots import describe_controllers
from marl_crowd.presets import preset_options
from marl_crowd.viewer import Session, ViewerApp, load_recording, save_recording
from marl_crowd.viewer.access import DEFAULT_OUT_DIR, ViewerAccess, check_address
from marl_crowd.viewer.recording import check_destination

ERRORS = (*USER_ERRORS, OSError)  # a file or address the command line names that cannot be used


def start(argv: list[str] | None = None) -> tuple[ViewerApp | None, float | None]:
    """Parse and check the command line, then record (returns ``(None, None)``) or start the server:
    ``(app, max_seconds)``, the app's server listening, nothing ticking yet."""
    parser = make_parser(__doc__)
    parser.add_argument("--controller", default="cvar_bf_qp", help=f"{describe_controllers()} (default cvar_bf_qp)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default=None, help="a world preset (marl_crowd.PRESETS), e.g. ood_dense")
    parser.add_argument(
        "--offer",
        action="append",
        default=[],
        metavar="CONTROLLER",
        help="another controller the panel offers (a policy file, an import path, a name with options); repeatable",
    )
    parser.add_argument(
        "--policy-dir",
        metavar="DIR",
        help="offer every policy file (*.pt) under DIR, except training checkpoints model_<it>.pt",
    )
    parser.add_argument(
        "--out-dir",
        default=DEFAULT_OUT_DIR,
        help=f"the folder the panel saves recordings into and replays from (default {DEFAULT_OUT_DIR})",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, loopback)")
    parser.add_argument("--port", type=int, default=0, help="0..65535; 0 (default): a free port")
    parser.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --host other machines can reach: anyone there can watch and steer the viewer",
    )
    parser.add_argument("--replay", nargs="+", metavar="NPZ", help="replay one recording, or two side by side")
    parser.add_argument("--record", metavar="NPZ", help="play one episode without a server, save it here and exit")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="let --record replace an existing file, and the panel's Save one in --out-dir",
    )
    parser.add_argument("--play", action="store_true", help="start playing at once")
    parser.add_argument("--max-seconds", type=float, default=None, help="stop the server after this long")
    args = parser.parse_args(argv)
    if args.replay and len(args.replay) > 2:
        parser.error("--replay takes one or two recordings")
    if args.max_seconds is not None and not 0 <= args.max_seconds < math.inf:
        parser.error(f"--max-seconds must be a finite number >= 0, got {args.max_seconds}")
    try:  # every file and address the command line names is checked before an episode is played
        if args.record:
            check_destination(args.record, overwrite=args.overwrite)
        else:
            remote = check_address(args.host, args.port, allow_remote=args.allow_remote)
        base = {
            **(preset_options(args.preset) if args.preset else {}),
            **controller_world_options(args.controller, world_kwargs_from_args(args), args.preset),
        }
        session = Session(args.controller, seed=args.seed, **world_options(parser, args, base=base))
        if not args.record:
            for name in args.offer:
                make_controller(name, session.world)
            access = ViewerAccess.build(
                args.controller,
                session.world.config.pedestrians.policy,
                offer=args.offer,
                policy_dir=args.policy_dir,
                out_dir=args.out_dir,
                replays=args.replay or (),
                overwrite=args.overwrite,
            )
            recordings = [load_recording(path) for path in args.replay or ()]
    except ERRORS as error:
        parser.error(str(error))

    if args.record:
        recording = session.run_episode()
        try:
            save_recording(recording, args.record, overwrite=args.overwrite)
        except ERRORS as error:
            parser.error(str(error))
        print(f"recorded {len(recording)} frames of {args.controller} (seed {args.seed}) to {args.record}")
        return None, None

    import viser

    server = viser.ViserServer(host=args.host, port=args.port, label="marl_crowd viewer", verbose=False)
    app = ViewerApp(server, session, access)
    if recordings:
        app.show_recordings(recordings)
    if args.play:
        app.play()
    url = f"http://{args.host}:{server.get_port()}"
    if remote:
        print(
            f"warning: {url} can be reached from other machines, and viser has no password: anyone who opens it "
            f"can watch and steer this viewer (play, reset, choose among the offered controllers, save recordings "
            f"into {args.out_dir}); to watch from another machine safely, listen on 127.0.0.1 and forward the port "
            f"over SSH instead",
            file=sys.stderr,
            flush=True,
        )
    print(f"marl_crowd viewer at {url}  (Ctrl-C to stop)", flush=True)
    return app, args.max_seconds


def main(argv: list[str] | None = None) -> ViewerApp | None:
    app, max_seconds = start(argv)
    if app is None:
        return None
    stop = threading.Event()
    if max_seconds is not None:
        timer = threading.Timer(max_seconds, stop.set)
        timer.daemon = True  # Ctrl-C before the deadline must not wait for it
        timer.start()
    try:
        app.run(stop=stop)
    except KeyboardInterrupt:
        pass
    finally:
        app.server.stop()
    return app
