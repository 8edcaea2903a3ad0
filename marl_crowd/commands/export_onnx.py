"""Export trained policy files to ONNX for the numpy runtime (``marl_crowd.safety.deploy.DeployedPolicy``).

Each ``POLICY.pt`` gives ``OUT_DIR/POLICY.onnx``: the network (normaliser included) up to the
safety layer's QP, which the runtime solves in numpy (docs/deploy.md). Needs the ``deploy`` extra.

    python scripts/export_onnx.py docs/reproduction/policies/cvar_bf_unicycle_s0.pt --out-dir deployed
"""

from __future__ import annotations

import os

from marl_crowd.cli import USER_ERRORS, make_parser


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("policies", nargs="+", help="policy files (*.pt) to export")
    parser.add_argument("--out-dir", default=".", help="folder of the .onnx files (default: the current one)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing .onnx files")
    args = parser.parse_args(argv)
    from marl_crowd.policies.actors.onnx_export import export_onnx  # needs onnx: only once the arguments parse

    os.makedirs(args.out_dir, exist_ok=True)
    for policy in args.policies:
        out = os.path.join(args.out_dir, os.path.splitext(os.path.basename(policy))[0] + ".onnx")
        if os.path.exists(out) and not args.overwrite:
            parser.error(f"{out} exists; pass --overwrite to replace it")
        try:
            settings = export_onnx(policy, out)
        except USER_ERRORS as error:  # ExportError is a ValueError
            parser.error(str(error))
        runtime = "network + numpy QP" if "filter" in settings else "network"
        print(f"{policy} -> {out} ({settings['method']}, {runtime})")
