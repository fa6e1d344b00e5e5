"""How far the model's own arithmetic is from this machine's limit.

FLOPs of one encoder call and one decoder step are counted from the shapes that
onnxruntime's profiler records for every node it actually runs (its fused kernels
included), not from a hand-written formula of the architecture: a matrix product
(MatMul, FusedMatMul, Gemm) counts 2 x M x K x N, every other node one FLOP per output
element (a graph with convolutions is refused: the profile does not record their kernels). The machine's rate is
what this process's BLAS reaches on one core for a large float32 matrix product.
"""

from __future__ import annotations

import json
import tempfile
import time
from math import prod
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.speech.onnx_model import OnnxGestureModel

MATRIX_PRODUCTS = frozenset({"MatMul", "FusedMatMul", "Gemm", "MatMulInteger", "QLinearMatMul"})


def _shapes(entries: list[dict[str, list[int]]]) -> list[list[int]]:
    return [next(iter(entry.values())) for entry in entries]


def node_flops(op_name: str, inputs: list[list[int]], outputs: list[list[int]]) -> tuple[float, bool]:
    """(FLOPs, whether it is a matrix product or convolution) of one profiled node."""
    out = outputs[0] if outputs else []
    if op_name in MATRIX_PRODUCTS and inputs and len(out) >= 2:
        a = inputs[0]
        # The profile lists activations only: a weight (an initializer) is missing, and
        # then A is (..., M, K). Two activations (attention) may come transposed: K is
        # A's dimension that is not the output's M.
        inner = a[-1] if len(inputs) == 1 or a[-2] == out[-2] else a[-2]
        return 2.0 * prod(out) * inner, True
    if op_name in ("Conv", "FusedConv"):  # not in the shipped graphs; its weights are unlisted too
        raise ValueError(f"cannot count {op_name} FLOPs from a profile (its kernel shape is not recorded)")
    return float(sum(prod(shape) for shape in outputs)), False


def graph_flops(path: Path, feeds: dict[str, np.ndarray]) -> dict[str, float]:
    """Run the graph once with onnxruntime's profiler on; the FLOPs of that run."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as directory:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(directory) / "profile")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    products = other = 0.0
    nodes = 0
    for event in events:
        if event.get("cat") != "Node" or not event.get("name", "").endswith("_kernel_time"):
            continue
        args = event["args"]
        flops, is_product = node_flops(
            args["op_name"], _shapes(args.get("input_type_shape", [])), _shapes(args.get("output_type_shape", []))
        )
        nodes += 1
        if is_product:
            products += flops
        else:
            other += flops
    return {"matrix_flops": products, "other_flops": other, "nodes": nodes}


def model_flops(model: OnnxGestureModel) -> dict[str, Any]:
    """FLOPs of one encoder call and one decoder step (one session), and per second of
    a session's audio: fps / keyframe_interval of each."""
    state = model.empty_state()
    decoder_feeds = {
        "previous_pose": np.zeros((1, model.motion_dim), np.float32),
        "style": np.zeros((1, model.style_dim), np.float32),
        "memory": np.zeros((1, model.cross_window, model.d_model), np.float32),
        "cache_k": state.cache_k[:, None],
        "cache_v": state.cache_v[:, None],
        "cache_valid": state.cache_valid[None],
    }
    if model.pose_tokens:  # the step's pose-token draw (models/speech/onnx_model.TokenDraws)
        decoder_feeds["token_noise"] = np.zeros((1, model.pose_tokens), np.float32)
    encoder_feeds = {
        "features": np.zeros((1, model.keyframe_interval, model.encoder_input_dim), np.float32),
        "encoder_state": model.initial_encoder_state[None],
    }
    decoder = graph_flops(model.directory / "decoder_step.onnx", decoder_feeds)
    encoder = graph_flops(model.directory / "encoder.onnx", encoder_feeds)
    calls_per_s = model.fps / model.keyframe_interval
    total = lambda counts: counts["matrix_flops"] + counts["other_flops"]  # noqa: E731
    per_second = calls_per_s * (total(decoder) + total(encoder))
    return {
        "decoder_step": decoder,
        "encoder_call": encoder,
        "calls_per_session_second": calls_per_s,
        "flops_per_session_second": per_second,
    }


def core_flop_rate(seconds: float = 1.0, size: int = 1024) -> float:
    """float32 FLOP/s of one core: a size^3 matrix product through numpy's BLAS, held to
    one thread, median over about ``seconds`` of repeats."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size)).astype(np.float32)
    b = rng.standard_normal((size, size)).astype(np.float32)
    times: list[float] = []
    with threadpool_limits(limits=1):
        a @ b  # warm
        deadline = time.perf_counter() + seconds
        while time.perf_counter() < deadline or len(times) < 3:
            began = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - began)
    return 2.0 * size**3 / float(np.median(times))


def arithmetic_report(model: OnnxGestureModel) -> dict[str, Any]:
    """The model's FLOPs per session-second beside one core's measured rate."""
    counted = model_flops(model)
    rate = core_flop_rate()
    per_second = counted["flops_per_session_second"]
    return {
        **counted,
        "core_flops_per_s": rate,
        "core_share_per_session_percent": 100.0 * per_second / rate,
        "sessions_per_core_at_that_rate": rate / per_second,
    }


def arithmetic_line(report: dict[str, Any]) -> str:
    decoder, encoder = report["decoder_step"], report["encoder_call"]
    return (
        f"Model arithmetic (counted from onnxruntime's profile): decoder step "
        f"{(decoder['matrix_flops'] + decoder['other_flops']) / 1e6:.2f} MFLOP, encoder call "
        f"{(encoder['matrix_flops'] + encoder['other_flops']) / 1e6:.2f} MFLOP; "
        f"{report['flops_per_session_second'] / 1e6:.1f} MFLOP per session-second "
        f"({report['calls_per_session_second']:.0f} of each); "
        f"one core here reaches {report['core_flops_per_s'] / 1e9:.1f} GFLOP/s "
        f"(float32 1024^3 product, one thread), so the arithmetic is "
        f"{report['core_share_per_session_percent']:.3f} % of a core per session "
        f"({report['sessions_per_core_at_that_rate']:.0f} sessions per core if nothing else cost)."
    )
