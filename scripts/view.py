"""Watch, record, replay and compare crowd episodes in the browser (viser web viewer).

    python scripts/view.py                                   # live, CVaR-BF-QP robot, seed 0
    python scripts/view.py --controller run/policy.pt --play # a trained policy, playing at once
    python scripts/view.py --controller cvar_bf_qp --seed 3 --record cvar.npz   # no server: record and exit
    python scripts/view.py --replay cvar.npz policy.npz      # two recordings side by side

The server listens on localhost (a free port unless ``--port``) and prints its URL; it needs no
GPU and no internet (viser serves its own client). All world options (``--num-pedestrians 30``,
``--preset ood_orca``...) are accepted.
"""

from __future__ import annotations

import threading

from marl_crowd.cli import USER_ERRORS, make_parser, world_options
from marl_crowd.config import world_kwargs_from_args
from marl_crowd.evaluation import controller_world_options
from marl_crowd.presets import preset_options
from marl_crowd.viewer import Session, ViewerApp, save_recording
from policies.robots import describe_controllers


def main(argv: list[str] | None = None) -> ViewerApp | None:
    parser = make_parser(__doc__)
    parser.add_argument("--controller", default="cvar_bf_qp", help=f"{describe_controllers()} (default cvar_bf_qp)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default=None, help="a world preset (marl_crowd.PRESETS), e.g. ood_dense")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0, help="0 (default): a free port")
    parser.add_argument("--replay", nargs="+", metavar="NPZ", help="replay one recording, or two side by side")
    parser.add_argument("--record", metavar="NPZ", help="play one episode without a server, save it here and exit")
    parser.add_argument("--overwrite", action="store_true", help="let --record replace an existing file")
    parser.add_argument("--play", action="store_true", help="start playing at once")
    parser.add_argument("--max-seconds", type=float, default=None, help="stop the server after this long")
    args = parser.parse_args(argv)
    if args.replay and len(args.replay) > 2:
        parser.error("--replay takes one or two recordings")
    try:
        base = {**(preset_options(args.preset) if args.preset else {}),
                **controller_world_options(args.controller, world_kwargs_from_args(args), args.preset)}
        session = Session(args.controller, seed=args.seed, **world_options(parser, args, base=base))
    except USER_ERRORS as error:
        parser.error(str(error))

    if args.record:
        recording = session.run_episode()
        save_recording(recording, args.record, overwrite=args.overwrite)
        print(f"recorded {len(recording)} frames of {args.controller} (seed {args.seed}) to {args.record}")
        return None

    import viser

    server = viser.ViserServer(host=args.host, port=args.port, label="marl_crowd viewer", verbose=False)
    app = ViewerApp(server, session)
    if args.replay:
        app.replay(*args.replay)
    if args.play:
        app.play()
    print(f"marl_crowd viewer at http://{args.host}:{server.get_port()}  (Ctrl-C to stop)", flush=True)
    stop = threading.Event()
    if args.max_seconds is not None:
        timer = threading.Timer(args.max_seconds, stop.set)
        timer.daemon = True  # Ctrl-C before the deadline must not wait for it
        timer.start()
    try:
        app.run(stop=stop)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return app


if __name__ == "__main__":
    main()
