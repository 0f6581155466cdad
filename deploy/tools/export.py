"""Export a saved policy's network as ONNX or TorchScript, loaded back and
checked against the network on sample observations before the file appears;
docs/export.md says what the model takes and gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import RefusedInput
from common.files import UnsafeFile, refuse_unless_regular, write_atomic
from deploy.tools.liveline import LiveLine
from deploy.tools.policy import SavedPolicy

FORMATS = ("onnx", "torchscript")
DEFAULT_FILES = {"onnx": "policy.onnx", "torchscript": "policy.pt"}  # in the run directory, when --out is not given
EXPORT_EXTRA = "pip install 'qfleet[export]'"
SAMPLE_COPIES, SAMPLE_STEPS = 8, 32  # 256 sample observations
TOLERANCE = 1e-4  # of max(1, |Q|)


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
    from common.envs import env_seed, make_copies, reset_copies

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


def write_onnx(policy: SavedPolicy, module, example: np.ndarray) -> bytes:
    """The ONNX model's bytes (one self-contained proto: no external data)."""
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
    assert program is not None, "torch.onnx.export with dynamo=True returns its ONNXProgram"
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
    return model.SerializeToString()


def run_onnx(model: bytes):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    return lambda obs: session.run(["q"], {"obs": obs})[0]


def write_torchscript(module, example: np.ndarray) -> bytes:
    """The traced module as torch.jit.save writes it."""
    import io
    import warnings

    import torch

    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # torch.jit's deprecation notice
        traced = torch.jit.trace(module, torch.from_numpy(example[:2]))
        buffer = io.BytesIO()
        torch.jit.save(traced, buffer)
    return buffer.getvalue()


def run_torchscript(model: bytes):
    import io
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = torch.jit.load(io.BytesIO(model))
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


def check_out(out: Path) -> None:
    """ExportError (one line) unless `out` is a new path or a regular file:
    a device (/dev/null, /dev/full), a FIFO, a directory or a link is never
    written through or replaced."""
    try:
        refuse_unless_regular(out, "an exported model")
    except UnsafeFile as e:
        raise ExportError(str(e)) from None


def export(policy: SavedPolicy, fmt: str, out: Path, phase=lambda _: None) -> dict:
    """Export, check against the network's own Q, then write into place; returns what was checked.

    The model is made and checked in memory and written by write_atomic: a
    model that does not match writes nothing, and `out` is replaced only if
    it is a regular file (ExportError otherwise, checked before and after)."""
    from common.nets import make_inference

    check_out(out)
    phase("sampling observations")
    samples = sample_observations(policy)
    expected = make_inference(policy.spec, policy.weights)(samples)
    phase("building the torch module")
    from common.nets.torch_module import TorchInference  # torch: only once it is needed

    module = TorchInference(policy.spec, policy.weights).module
    phase(f"exporting ({fmt})")
    if fmt == "onnx":
        model = write_onnx(policy, module, samples)
        phase("checking with onnxruntime")
        run = run_onnx(model)
    else:
        model = write_torchscript(module, samples)
        phase("checking with torch.jit.load")
        run = run_torchscript(model)
    worst = max(compare(expected[:1], run(samples[:1])), compare(expected, run(samples)))
    try:
        write_atomic(out, model)
    except UnsafeFile as e:  # planted while it exported
        raise ExportError(str(e)) from None
    return {"samples": len(samples), "max_rel_diff": worst, "bytes": len(model)}
