"""`qfleet export`: a run's greedy Q-network as a standard ONNX model or as TorchScript.

    qfleet export RUN_DIR|CHECKPOINT_FILE --format onnx|torchscript --out FILE [--latest]

The network is the run's best policy (the confirmed one, else the
best-scoring one evaluated), or with --latest the online network of its
latest checkpoint (loaded as `qfleet eval` loads it:
deploy/eval_cli.load_policy), rebuilt as qfleet's
torch module (common/nets/torch_module.QNetwork) and exported:

- onnx: torch.onnx.export (the torch.export-based exporter, which needs
  onnxscript), one self-contained file. Input `obs`: float32 [N, *obs_shape],
  N dynamic. For a vector env that is the observation (Discrete
  observations one-hot); for an image env it is the stack the network sees,
  (frame_stack * C, H, W) channels first, as float32 *of the stored values*:
  0-255 for uint8 pixels and 0/1 for boolean maps, not scaled (the model
  multiplies by its input scale, 1/255 for pixels, itself). Output `q`:
  float32 [N, num_actions]; the greedy action is its argmax. The model's
  metadata (metadata_props) names the env, the observation shape, the scale
  and the checkpoint.
- torchscript: torch.jit.trace of the same module on a float32 batch, saved
  with torch.jit.save; load it with torch.jit.load and call it on the same
  float32 input.

Before anything is written, the exported file is loaded back (onnxruntime
or torch.jit.load) and run on sample observations: those of the run's env
through qfleet's own observation path (random actions from a fixed seed, the
stacks for images), at batch 1 and at the whole batch. Its Q values must
equal the network's own (the inference `qfleet eval` and the collectors run)
within 1e-4 of max(1, |Q|), and its greedy actions must be the same wherever
the best two Q values are further apart than that; otherwise nothing is
written and the command says by how much they differ (exit status 1). The
file is written to a temporary name and renamed, so FILE is either the
checked export or untouched.

ONNX needs the optional extra `export` (onnx, onnxscript, onnxruntime:
pip install 'qfleet[export]'); TorchScript needs only torch. On a terminal
the export shows its phase on one live line (stderr).

Exit status: 0; 2 for bad input (no checkpoint, a corrupted one, an unknown
format, a missing extra); 1 when the exported model does not match.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from common.errors import RefusedInput
from deploy.tools.evaluate import SavedPolicy, load_policy, make_copies, reset_copies
from deploy.tools.liveline import LiveLine

FORMATS = ("onnx", "torchscript")
DEFAULT_FILES = {"onnx": "policy.onnx", "torchscript": "policy.pt"}  # in the run directory, when --out is not given
EXPORT_EXTRA = "pip install 'qfleet[export]'"
SAMPLE_COPIES, SAMPLE_STEPS = 8, 32  # 256 sample observations
TOLERANCE = 1e-4  # of max(1, |Q|)

EPILOG = """\
examples:
  qfleet export runs/CartPole-v1-20250101-120000                  # writes runs/CartPole-v1-20250101-120000/policy.onnx
  qfleet export runs/CartPole-v1-20250101-120000 --format onnx --out cartpole.onnx
  qfleet export runs/CartPole-v1-20250101-120000 --format torchscript --out cartpole.pt
  qfleet export runs/pong/checkpoint/learner-200000.msgpack --format onnx --out pong.onnx

input `obs`: float32 [N, *obs_shape] (images: the stacked frames' stored values, 0-255);
output `q`: float32 [N, actions]. onnx needs the extra `export`: pip install 'qfleet[export]'
"""


class ExportError(RefusedInput):
    """An export that cannot be made here (unknown format, missing extra, unwritable file)."""


class MismatchError(RuntimeError):
    """The exported model's Q values differ from the network's own."""


class Phases(LiveLine):
    """The export's current phase on one live line of a terminal (stderr)."""

    def __call__(self, phase: str) -> None:
        self.show(f"[{self.clock() - self.start:6.1f}s] export  {phase}...")


def check_extra(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if fmt == "onnx":
        for module in ("onnx", "onnxscript", "onnxruntime"):
            try:
                __import__(module)
            except ImportError:
                raise ExportError(f"--format onnx needs {module}: {EXPORT_EXTRA}") from None


def sample_observations(policy: SavedPolicy, seed: int = 0) -> np.ndarray:
    """Network inputs (N, *obs_shape) float32 from the run's env: random
    actions, qfleet's observation view (stacks for images), the stored values."""
    from actors.observations import observation_view
    from common.envs import env_seed

    vec = make_copies(policy.config.env, SAMPLE_COPIES)
    try:
        rng = np.random.default_rng(seed)
        view = observation_view(policy.obs, SAMPLE_COPIES, keep_frames=False)
        raw = reset_copies(vec, policy.config.env, [env_seed(seed + k) for k in range(SAMPLE_COPIES)])
        view.reset(raw)
        ended = np.zeros(SAMPLE_COPIES, dtype=bool)
        samples = [view.net_input().astype(np.float32)]
        for _ in range(SAMPLE_STEPS - 1):
            raw, _, terminated, truncated, _ = vec.step(rng.integers(policy.spec.num_actions, size=SAMPLE_COPIES))
            view.step(raw, ended)
            ended = terminated | truncated
            samples.append(view.net_input().astype(np.float32))
    finally:
        vec.close()
    return np.concatenate(samples)


def write_onnx(policy: SavedPolicy, module, path: Path, example: np.ndarray) -> None:
    import logging
    import warnings

    import onnx
    import torch

    # The exporter logs a warning per torchvision op it skips (torchvision is not installed: not needed).
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    batch = torch.export.Dim("N", min=1)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            (torch.from_numpy(example[:2]),),
            input_names=["obs"],
            output_names=["q"],
            dynamic_shapes=({0: batch},),
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    model = program.model_proto
    onnx.helper.set_model_props(
        model,
        {
            "qfleet.env_id": policy.config.env.id,
            "qfleet.obs_shape": ",".join(map(str, policy.spec.input_shape)),
            "qfleet.input_scale": repr(policy.spec.input_scale),
            "qfleet.num_actions": str(policy.spec.num_actions),
            "qfleet.checkpoint": str(policy.source),
            "qfleet.updates": str(policy.updates),
            "qfleet.input": "obs: float32 [N, *obs_shape], the stored values (images 0-255, not scaled)",
        },
    )
    onnx.checker.check_model(model)
    onnx.save_model(model, str(path))


def run_onnx(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return lambda obs: session.run(["q"], {"obs": obs})[0]


def write_torchscript(module, path: Path, example: np.ndarray) -> None:
    import warnings

    import torch

    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # torch.jit's deprecation notice
        traced = torch.jit.trace(module, torch.from_numpy(example[:2]))
        torch.jit.save(traced, str(path))


def run_torchscript(path: Path):
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = torch.jit.load(str(path))
    loaded.eval()

    def run(obs):
        with torch.no_grad():
            return loaded(torch.from_numpy(obs)).numpy()

    return run


def compare(expected: np.ndarray, got: np.ndarray) -> float:
    """The largest |Q difference| relative to max(1, |Q|); raises MismatchError
    past TOLERANCE or where a clear greedy choice differs."""
    if got.shape != expected.shape:
        raise MismatchError(f"the exported model gives Q of shape {got.shape}, the network {expected.shape}")
    scale = max(1.0, float(np.abs(expected).max()))
    worst = float(np.abs(got - expected).max()) / scale
    if not np.isfinite(worst) or worst > TOLERANCE:
        raise MismatchError(
            f"its Q values differ from the network's by up to {worst:.3g} of max(1, |Q|) (limit {TOLERANCE:g})"
        )
    top2 = np.sort(expected, axis=1)[:, -2:] if expected.shape[1] > 1 else None
    if top2 is not None:
        clear = (top2[:, 1] - top2[:, 0]) > TOLERANCE * scale
        if np.any(clear & (got.argmax(1) != expected.argmax(1))):
            raise MismatchError("its greedy actions differ from the network's")
    return worst


def export(policy: SavedPolicy, fmt: str, out: Path, phase=lambda _: None) -> dict:
    """Export, check against the network's own Q, then rename into place; returns what was checked."""
    from common.nets import make_inference

    phase("sampling observations")
    samples = sample_observations(policy)
    expected = make_inference(policy.spec, policy.weights)(samples)
    phase("building the torch module")
    from common.nets.torch_module import TorchInference  # torch: only once it is needed

    module = TorchInference(policy.spec, policy.weights).module
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    try:
        phase(f"exporting ({fmt})")
        if fmt == "onnx":
            write_onnx(policy, module, tmp, samples)
            phase("checking with onnxruntime")
            run = run_onnx(tmp)
        else:
            write_torchscript(module, tmp, samples)
            phase("checking with torch.jit.load")
            run = run_torchscript(tmp)
        worst = max(compare(expected[:1], run(samples[:1])), compare(expected, run(samples)))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"samples": len(samples), "max_rel_diff": worst, "bytes": out.stat().st_size}


# ---------------------------------------------------------------- the command


def add_export_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `export` on the CLI's subparsers; its func is `export_main`."""
    p = subparsers.add_parser(
        "export",
        help="write a run's greedy Q-network as ONNX or TorchScript, checked against the network",
        description="Export a run's best policy (the confirmed one, else the best-scoring one evaluated; "
        "--latest: its latest checkpoint) as an ONNX model or TorchScript.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN_DIR|CHECKPOINT_FILE", help="a run directory, its checkpoint/, or a file in it")
    # Checked by check_extra, not argparse's choices: a wrong one is one line, like every other refusal.
    p.add_argument("--format", default="onnx", metavar="onnx|torchscript", help="onnx (the default) or torchscript")
    p.add_argument(
        "--out", type=Path, help="the file to write (default: RUN_DIR/policy.onnx, or policy.pt for torchscript)"
    )
    p.add_argument(
        "--latest", action="store_true", help="export the latest checkpoint's network, not the run's best policy"
    )
    p.set_defaults(func=export_main)
    return p


def _fail(message: str, status: int = 2) -> int:
    print(f"qfleet export: {message}", file=sys.stderr)
    return status


def export_main(args: argparse.Namespace) -> int:
    try:
        with Phases() as phases:  # the live line is cleared before any message below
            check_extra(args.format)
            if args.out is not None and not args.out.parent.is_dir():
                raise ExportError(f"--out {args.out}: no directory {args.out.parent}")
            phases("reading the checkpoint")
            policy = load_policy(args.run, latest=args.latest)
            if args.out is None:
                args.out = policy.run_dir / DEFAULT_FILES[args.format]
            checked = export(policy, args.format, args.out, phases)
    except RefusedInput as e:
        return _fail(str(e))
    except MismatchError as e:
        return _fail(f"the exported {args.format} model does not match the network, so nothing was written: {e}", 1)
    except OSError as e:
        return _fail(f"--out {args.out}: cannot write ({e.strerror or e})", 1)
    shape = ", ".join(map(str, policy.spec.input_shape))
    print(
        f"{args.out}: {args.format}, {policy.config.env.id}, {policy.what} at update {policy.updates:,}; input obs float32 [N, {shape}]"
        f"{' (stored values, not scaled)' if policy.obs.is_image else ''}, output q float32 [N, {policy.spec.num_actions}]; "
        f"checked on {checked['samples']} observations (largest difference {checked['max_rel_diff']:.1e} of max(1, |Q|)); "
        f"{checked['bytes']:,} bytes"
    )
    return 0
