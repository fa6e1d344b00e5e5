"""The bench scenarios that print a table (tools/bench/command.py dispatches to them): each writes
its figures to ``--output`` and returns its Markdown table; and the tables' helpers."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
from pathlib import Path
from typing import Any

from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
from gesturestream.server import event_loop
from gesturestream.tools.bench.flops import arithmetic_line, arithmetic_report


def machine(loop: str = "auto") -> dict[str, Any]:
    return {
        "event_loop": event_loop.resolve(loop),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor(),
    }


def _load_cell(row: dict[str, Any]) -> str:
    """The inference worker's busy share while the most sessions ran (/healthz)."""
    load = row.get("inference_load") or {}
    if load.get("busy_share_p50") is None:
        return "-"
    return f"{100 * load['busy_share_p50']:.0f} / {100 * load['busy_share_max']:.0f}, {100 * load['session_share_p50']:.2f}"


def sessions_cell(row: dict[str, Any]) -> str:
    """The clients, and with a load limit how many of them it refused (server_busy, or
    server_full while too many starts waited for room)."""
    limit = row.get("max_load_pct", 0)
    refused, shed = row.get("refused_busy", 0), row.get("shed", 0)
    return f"{row['sessions']} ({refused} refused, {shed} shed: {limit:g} %)" if limit else str(row["sessions"])


def speech_markdown(rows: list[dict[str, Any]], arithmetic: dict[str, Any] | None = None) -> str:
    lines = [
        "| model | inference | pacing | wire | chunk (ms) | stagger (s) | sessions (refused, shed: load limit %) "
        "| frames (expected) | dropped "
        "| end-to-end p50 / p95 / p99 (ms) | compute p50 / p95 / p99 (ms) | pacing lateness p50 / p99 / max (ms) "
        "| client jitter p50 / p95 / p99 (ms) | first frame p50 (ms) | decoder batch p50 / max | server KB per session "
        "| CPU % of a core: server loop / inference / clients / stolen | per session: loop / inference "
        "| inference busy p50 / max, one session (% of its time) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e2e, compute = r["end_to_end_latency_ms"], r["compute_latency_ms"]
        batch = r["decoder_batch_sessions"]
        jitter = r["client_jitter_ms"]
        late = r.get("pacing_lateness_ms", {}) if r["pacing"] == "realtime" else {}
        cells = [
            Path(r["model"]).name,
            r.get("inference", "thread"),
            r["pacing"],
            r.get("wire", "livelink-json"),
            f"{r['chunk_ms']:g}",
            f"{r.get('stagger_s', 0.0):g}",
            sessions_cell(r),
            f"{r['frames']} ({r['expected_frames']})",
            str(r["dropped"]),
            " / ".join(str(e2e.get(k, "-")) for k in ("p50", "p95", "p99")),
            " / ".join(str(compute.get(k, "-")) for k in ("p50", "p95", "p99")),
            " / ".join(str(late.get(k, "-")) for k in ("p50", "p99", "max")),
            " / ".join(str(jitter.get(k, "-")) for k in ("p50", "p95", "p99")),
            str(r["first_frame_latency_ms"].get("p50", "-")),
            f"{batch.get('p50', '-')} / {batch.get('max', '-')}",
            str(r["server_kb_per_session"]),
            " / ".join(str(r.get("cpu_percent", {}).get(k, "-")) for k in CPU_KEYS),
            _per_session_cpu(r),
            _load_cell(r),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if arithmetic is not None:
        lines += ["", arithmetic_line(arithmetic)]
    return "\n".join(lines) + "\n"


def _per_session_cpu(row: dict[str, Any]) -> str:
    cpu, sessions = row.get("cpu_percent", {}), max(1, int(row["sessions"]))
    keys = ("server_loop_process", "server_inference_processes")
    if not all(key in cpu for key in keys):
        return "-"
    return " / ".join(f"{cpu[key] / sessions:.2f}" for key in keys)


CPU_KEYS = ("server_loop_process", "server_inference_processes", "clients", "stolen_by_host")


def offline_markdown(result: dict[str, Any]) -> str:
    lines = ["| call | batch | p50 / p99 per call (ms) | per session p50 (ms) |", "|---|---|---|---|"]
    for key in ("decoder_step", "encoder_block"):
        for r in result[key]:
            call = f"{r['call_ms']['p50']} / {r['call_ms']['p99']}"
            lines.append(f"| {key} | {r['batch']} | {call} | {r['per_session_ms_p50']} |")
    lines += ["", "| audio (s) | sample rate (Hz) | frames | generation p50 (s) | times real time |", "|---|---|---|---|---|"]
    for r in result["offline_generation"]:
        cells = [f"{r['audio_s']:g}", str(r["sample_rate_hz"]), str(r["frames"]), str(r["seconds_p50"])]
        lines.append("| " + " | ".join([*cells, str(r["times_real_time"])]) + " |")
    lines += ["", "| batch | clips x audio (s) | processes | wall time (s) | times real time |", "|---|---|---|---|---|"]
    for r in result.get("offline_batch", []):
        cells = [r["kind"], f"{r['clips']} x {r['audio_s_each']:g}", str(r["processes"]), str(r["seconds"])]
        lines.append("| " + " | ".join([*cells, str(r["times_real_time"])]) + " |")
    lines += ["", f"Memory per live session (traced allocations, 50 pipelines): {result['memory_per_session_kb']} KB."]
    if "arithmetic" in result:
        lines += ["", arithmetic_line(result["arithmetic"])]
    return "\n".join(lines) + "\n"


def replicas(args: argparse.Namespace) -> str:
    from gesturestream.tools.bench import replicas as bench_replicas
    from gesturestream.tools.errors import CommandError

    haproxy = bench_replicas.find_haproxy()
    if haproxy is None:
        raise CommandError("the replicas scenario needs HAProxy (Debian: apt-get install haproxy)")
    if not args.haproxy_config.is_file():
        raise CommandError(f"--haproxy-config {args.haproxy_config}: no such file (run from the repository)")
    figures = event_loop.run(bench_replicas.replica_scenario(haproxy, args.haproxy_config), args.event_loop)
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), **figures}, indent=2))
    table = bench_replicas.markdown(figures)
    return table


def track(args: argparse.Namespace) -> str:
    from gesturestream.tools.commands.track import bench_track

    result = bench_track(args.seconds)
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), **result}, indent=2))
    ms = result["ms_per_frame"]
    table = (
        "| video | cores | frames | fps | ms per frame: decode / landmarks / retarget + filter | latency p50 / p99 (ms) |\n"
        "|---|---|---|---|---|---|\n"
        f"| {result['video']} | 1 (core {result['core']}) | {result['frames']} | {result['fps']} | "
        f"{ms['decode']} / {ms['landmarks']} / {ms['retarget']} | {result['latency_ms_p50']} / {result['latency_ms_p99']} |\n"
    )
    return table


def stream(args: argparse.Namespace, counts: list[int]) -> str:
    from gesturestream.tools.bench import offline as bench_offline

    stream_rows = bench_offline.streaming_cost(
        args.model, counts, args.seconds, args.chunk_ms, args.passes_per_chunk, args.face == "on"
    )
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), "rows": stream_rows}, indent=2))
    table = "| sessions | audio (s) | chunk (ms) | passes per chunk | frames | CPU % of a core | per session "
    table += "| decoder batch p50 |\n|---|---|---|---|---|---|---|---|\n"
    for r in stream_rows:
        cells = [r["sessions"], r["audio_s"], r["chunk_ms"], r["passes_per_chunk"], r["frames"], r["cpu_percent_of_a_core"]]
        table += "| " + " | ".join(str(c) for c in [*cells, r["per_session_percent"], r["decoder_batch_p50"]]) + " |\n"
    return table


def instructions(args: argparse.Namespace, counts: list[int]) -> str:
    from gesturestream.tools.bench import instructions as bench_instructions

    models = [Path(m).resolve() for m in args.models.split(",")] if args.models else None
    sessions = counts[0] if counts else 8
    result, table = {}, ""
    if args.side in ("inference", "both"):
        result = bench_instructions.measure(sessions, args.seconds, args.face == "on", args.against, models=models)
        table = bench_instructions.markdown(result)
    if args.side in ("serving", "both"):
        result["serving"] = bench_instructions.measure_serving(sessions, args.seconds)
        table += "\n" + bench_instructions.serving_markdown(result["serving"])
    if args.side == "framing":
        from gesturestream.tools.bench import framing as bench_framing

        result = bench_framing.measure_framing(args.seconds, args.against)
        table = bench_framing.framing_markdown(result)
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), **result}, indent=2))
    return table


def offline(args: argparse.Namespace) -> str:
    from gesturestream.tools.bench import offline as bench_offline

    result = bench_offline.offline(args.model)
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), **result}, indent=2))
    table = offline_markdown(result)
    return table


def speech(args: argparse.Namespace, counts: list[int]) -> str:
    from gesturestream.tools.bench import speech as bench_speech

    common = bench_speech.SpeechRowOptions(
        wire=args.wire,
        stagger_s=args.stagger_s,
        inference=args.inference,
        inference_processes=args.inference_processes,
        event_loop=args.event_loop,
        margin_ms=args.margin_ms,
        pass_ms=args.pass_ms,
        max_load_pct=args.max_load,
        shed_late_s=args.shed_late_s,
        face=args.face == "on",
    )

    async def rows_for() -> list[dict[str, Any]]:
        rows = []
        if args.models:
            for directory in args.models.split(","):
                rows.append(await bench_speech.speech_row(1, args.seconds, args.chunk_ms, Path(directory)))
                print(json.dumps(rows[-1]), flush=True)
        for count in counts:
            rows.append(await bench_speech.speech_row(count, args.seconds, args.chunk_ms, args.model, common))
            print(json.dumps(rows[-1]), flush=True)
        for count in [int(c) for c in args.realtime_sessions.split(",") if c]:
            realtime = dataclasses.replace(common, pacing="realtime")
            row = await bench_speech.speech_row(count, args.seconds, args.chunk_ms, args.model, realtime)
            rows.append(row)
            print(json.dumps(rows[-1]), flush=True)
        return rows

    speech_rows = event_loop.run(rows_for(), args.event_loop)
    arithmetic = arithmetic_report(OnnxGestureModel.load(args.model or DEFAULT_MODEL_DIR))
    output = {"machine": machine(args.event_loop), "rows": speech_rows, "arithmetic": arithmetic}
    args.output.write_text(json.dumps(output, indent=2))
    table = speech_markdown(speech_rows, arithmetic)
    return table
