"""`qfleet export`: a run's greedy Q-network as ONNX or TorchScript, checked
against the network before it is written (deploy/tools/export.py does it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from common.errors import RefusedInput
from deploy.cli.saved_policy import BEST_POLICY, add_policy_arguments
from deploy.cli.spine import OK, declare, fail
from deploy.tools.export import DEFAULT_FILES, ExportError, MismatchError, Phases, check_extra, check_out, export
from deploy.tools.policy import load_policy

HELP = "write a run's greedy Q-network as ONNX or TorchScript, checked against the network"
DESCRIPTION = f"Export {BEST_POLICY} as an ONNX model or TorchScript."

EPILOG = """\
examples:
  # writes runs/CartPole-v1-20250101-120000/policy.onnx
  qfleet export runs/CartPole-v1-20250101-120000
  qfleet export runs/four --format onnx --out cartpole.onnx
  qfleet export runs/four --format torchscript --out cartpole.pt
  qfleet export runs/pong/checkpoint/learner-200000.msgpack --out pong.onnx

input `obs`: float32 [N, *obs_shape] (images: the stacked frames' stored
values, 0-255); output `q`: float32 [N, actions]. onnx needs the extra
`export`: pip install 'qfleet[export]'
"""


def add_export_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `export` on the CLI's subparsers; its func is `export_main`."""
    p = declare(subparsers, "export", export_main, HELP, DESCRIPTION, EPILOG)
    # Checked by check_extra, not argparse's choices: a wrong one is one line, like every other refusal.
    p.add_argument("--format", default="onnx", metavar="onnx|torchscript", help="onnx (the default) or torchscript")
    p.add_argument(
        "--out", type=Path, help="the file to write (default: RUN_DIR/policy.onnx, or policy.pt for torchscript)"
    )
    # a run in an object store: its default --out (RUN_DIR/policy.onnx) goes back into it
    into_run = lambda args: DEFAULT_FILES.get(args.format, "policy.onnx")
    return add_policy_arguments(p, "export the latest checkpoint's network, not the run's best policy", into_run)


def export_main(args: argparse.Namespace) -> int:
    try:
        with Phases() as phases:  # the live line is cleared before any message below
            check_extra(args.format)
            if args.out is not None:
                if not args.out.parent.is_dir():
                    raise ExportError(f"--out {args.out}: no directory {args.out.parent}")
                check_out(args.out)  # a device, a FIFO, a directory or a link: refused before any work
            phases("reading the checkpoint")
            policy = load_policy(args.run, latest=args.latest)
            if args.out is None:
                args.out = policy.run_dir / DEFAULT_FILES[args.format]
            checked = export(policy, args.format, args.out, phases)
    except RefusedInput as e:
        return fail(str(e), "export")
    except MismatchError as e:
        return fail(
            f"the exported {args.format} model does not match the network, so nothing was written: {e}", "export", 1
        )
    except OSError as e:
        return fail(f"--out {args.out}: cannot write ({e.strerror or e})", "export", 1)
    shape = ", ".join(map(str, policy.spec.input_shape))
    print(
        f"{args.out}: {args.format}, {policy.config.env.id}, {policy.what} at update {policy.updates:,}; input obs float32 [N, {shape}]"
        f"{' (stored values, not scaled)' if policy.obs.is_image else ''}, output q float32 [N, {policy.spec.num_actions}]; "
        f"checked on {checked['samples']} observations (largest difference {checked['max_rel_diff']:.1e} of max(1, |Q|)); "
        f"{checked['bytes']:,} bytes"
    )
    return OK
