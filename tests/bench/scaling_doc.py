"""docs/scaling.md's figures, computed from docs/bench-results/ (collection.json, learner.json, cluster.json, scaling.json).

    python tests/bench/scaling_doc.py          (rewrites the generated parts of docs/scaling.md)

Every number in the doc's generated blocks comes from those results, so the
prose cannot drift from the benches (tests/unit/test_docs.py checks the doc
equals what this writes). A block sits between `<!-- generated: NAME -->` and
`<!-- end: NAME -->`; the text around the blocks is written by hand and
quotes no measurement.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "bench-results"
DOC = REPO / "docs" / "scaling.md"
SAMPLES_PER_INSERT = 2.0  # the default job's, which the benches measured
GPU_WHAT_IFS = (250_000, 1_000_000)  # samples/s of updates, not measurements
WHAT_IF_STEP_US = 100.0  # an env whose step costs this much CPU


def _load(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def _span(values, fmt: str = "{:.2f}", unit: str = "") -> str:
    lo, hi = min(values), max(values)
    return f"{fmt.format(lo)}{unit}" if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}–{fmt.format(hi)}{unit}"


def figures() -> dict:
    """The measured constants the blocks are written from."""
    coll, learn, cluster = _load("collection"), _load("learner"), _load("cluster")
    t = cluster["transport"]
    return {
        "collector_us": coll["inprocess_collector_cpu_us_per_step"],
        "collector_job_us": coll["default"]["collector_cpu_us_per_step"],
        "envs": coll["envs_per_collector"],
        "chunk": t["chunk"],
        "same_node_us": t["same_node"]["transport_us"],
        "cross_node_us": t["cross_node"]["transport_us"],
        "bytes": t["bytes_per_transition"],
        "shard_us": [row["shard_cpu_us_per_item"] for row in coll["scaling"]],
        "updates_per_s": learn["qfleet_updates_per_s"],
        "batch": learn["batch_size"],
        "sample_ms": learn["qfleet_timers_ms"]["timers/sample_ms"],
        "embedded": cluster["embedded"],
        "jobs": cluster["jobs"],
        "remote": _load("scaling")["latencies"],
    }


def costs(f: dict) -> str:
    u = f["updates_per_s"]
    sample_us = 1e3 * f["sample_ms"] / f["batch"]
    rows = [
        "| cost | measured | source |",
        "|---|---|---|",
        f"| a collector's CPU per env step ({f['envs']} copies, NumPy forward, n-step assembly) | "
        f"{_span(f['collector_us'])} µs (over Ray, in a job: {f['collector_job_us']:.2f} µs) | "
        "collection.json `inprocess_collector_cpu_us_per_step`, `default` |",
        f"| Ray transport per transition, both sides, sender on the shard's node | {f['same_node_us']:.3f} µs | "
        "cluster.json `transport.same_node` |",
        f"| the same, sender on another node (another raylet, TCP) | {f['cross_node_us']:.3f} µs | "
        "cluster.json `transport.cross_node` |",
        f"| a shard's CPU per transition in a job (receive, store, be sampled twice, priorities) | "
        f"{_span(f['shard_us'])} µs | collection.json `scaling` |",
        f"| the learner's CPU per update (batch {f['batch']}, one core; sampling over Ray included) | "
        f"{_span([1e3 / x for x in u], '{:.2f}')} ms: {_span(u, '{:,.0f}')} updates/s | learner.json `qfleet_updates_per_s` |",
        f"| the learner's sampling work per sampled transition (its side of the call) | {sample_us:.2f} µs "
        f"({f['sample_ms']:.3f} ms per minibatch) | learner.json `timers/sample_ms` |",
        f"| bytes per CartPole transition on the wire | {f['bytes']:.0f} B | cluster.json `transport.bytes_per_transition` |",
    ]
    per_s = 1e9 / 8 / f["bytes"]
    rows += [
        "",
        f"A chunk of {f['chunk']:,} CartPole transitions ({f['chunk'] * f['bytes'] / 1e3:,.0f} KB) travels inline in one",
        f"call, worker to worker; at {f['bytes']:.0f} bytes a transition, 1 Gbit/s carries about "
        f"{per_s / 1e6:.1f} million transitions/s,",
        "far above what a learner consumes below.",
    ]
    return "\n".join(rows)


def appetite(f: dict) -> str:
    u, b, s = f["updates_per_s"], f["batch"], SAMPLES_PER_INSERT
    absorbs = [x * b / s for x in u]
    per_collector = 1e6 / (f["collector_job_us"] + f["same_node_us"])
    shard_us, sample_us = max(f["shard_us"]), 1e3 * f["sample_ms"] / b
    lines = [
        f"- **CPU learner (measured):** U = {_span(u, '{:,.0f}')}, B = {b}, S = {s:g}: "
        f"**{_span(absorbs, '{:,.0f}')} transitions/s**.",
        "",
        f"One collector process on one core produces 1 / ({f['collector_job_us']:.2f} + {f['same_node_us']:.2f}) µs ≈ "
        f"**{round(per_collector, -3):,.0f} transitions/s** (its step in a job plus its side of the transport, from the table).",
        "",
        "| learner | absorbs (transitions/s) | collectors (one core each) | shards at ≤ 50% of a core each | "
        "the learner's own sampling CPU |",
        "|---|---|---|---|---|",
    ]

    def row(name: str, samples: list[float]) -> str:
        taken = [x / s for x in samples]
        collectors = [x / per_collector for x in taken]
        shard_share = [x * shard_us / 1e6 for x in taken]
        sampling = [x * sample_us / 1e6 for x in samples]
        return (
            f"| {name} | {_span([x / 1e3 for x in taken], '{:,.0f}', 'k')} | {_span(collectors, '{:.1f}')} | "
            f"1 (uses {_span([100 * x for x in shard_share], '{:.0f}', '%')} of a core) | "
            f"{_span(sampling, '{:.2f}')} core |"
        )

    lines.append(row(f"CPU, measured (U·B = {_span([x * b / 1e3 for x in u], '{:,.0f}', 'k')})", [x * b for x in u]))
    for what_if in GPU_WHAT_IFS:
        lines.append(row(f"GPU what-if, U·B = {what_if / 1e3:,.0f}k", [what_if]))
    step_us = f["collector_job_us"] + f["same_node_us"]
    lines += [
        "",
        f"So one collector process keeps up with a learner absorbing up to about {round(per_collector, -3):,.0f} transitions/s",
        f"(U·B/S), {round(per_collector * s, -3):,.0f} samples/s of updates at S = {s:g}; a shard keeps up with about",
        f"{0.5e6 / shard_us / 1e6:.1f} million new transitions/s at half a core ({shard_us:.2f} µs each), and the learner",
        f"process's own sampling and decoding costs {sample_us:.2f} µs per sampled transition. An env whose step",
        f"takes {WHAT_IF_STEP_US:.0f} µs of CPU makes a collector's transition about {WHAT_IF_STEP_US + step_us:.0f} µs "
        f"instead of {step_us:.0f}, and about",
        f"{(WHAT_IF_STEP_US + step_us) / step_us:.0f} times as many collectors can be fed.",
    ]
    return "\n".join(lines)


def cluster_table(f: dict) -> str:
    lines = [
        "| collectors | embedded steps/s | embedded updates/s | cluster steps/s | cluster updates/s | 1-minute load (cluster) |",
        "|---|---|---|---|---|---|",
    ]
    for e, j in zip(f["embedded"], f["jobs"]):
        lines.append(
            f"| {e['collectors']} | {e['env_steps_per_s']:,.0f} | {e['updates_per_s']:,.0f} | "
            f"{j['env_steps_per_s']:,.0f} | {j['updates_per_s']:,.0f} | {j.get('load_1min', 0):.1f} |"
        )
    ratios = [j["env_steps_per_s"] / e["env_steps_per_s"] for e, j in zip(f["embedded"], f["jobs"])]
    lines += ["", f"On one host the cluster layout runs at {_span(ratios)} of the embedded env-step rates."]
    return "\n".join(lines)


def remote(f: dict) -> str:
    """scaling.json (tests/bench/scaling_bench.py): the latency-bound CartPole with 1 to 64 collectors."""
    lines = []
    for latency, block in sorted(f["remote"].items(), key=lambda kv: float(kv[0])):
        seeds = sorted({r["seed"] for r in block["rows"]})
        eff = block["measured"]["efficiency"]
        lines += [
            f"**{latency} ms a step** ({len(seeds)} seed{'s' if len(seeds) > 1 else ''} a count, medians):",
            "",
            "| collectors | solved | command to confirmed solve (s) | speed-up | first transition (s) | "
            "learning (s) | speed-up | steady env steps/s | of linear | updates/s |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for t in block["table"]:
            n = t["collectors"]

            def num(x, fmt="{:.1f}"):
                return "–" if x is None else fmt.format(x)

            lines.append(
                f"| {n} | {t['solved']} | {num(t['median_command_to_solve_s'])} | {num(t['speedup'], '{:.2f}×')} | "
                f"{num(t['median_first_transition_s'])} | {num(t.get('median_learn_s'))} | "
                f"{num(t.get('learn_speedup'), '{:.2f}×')} | {t['median_steady_steps_per_s']:,} | "
                f"{num(eff.get(str(n)), '{:.0%}')} | {t['median_updates_per_s']:.0f} |"
            )
        p = block["predicted"]
        knee, last = block["measured"]["knee"], block["measured"].get("last_linear")
        appetite = (
            f"an appetite of {p['appetite_transitions_per_s']:,} transitions/s, the knee by appetite at "
            f"{p['knee_by_appetite']:.1f} collectors"
            if p["appetite_transitions_per_s"]
            else "no rate limiter, so no appetite knee"
        )
        lines += [
            "",
            f"Predicted from its 1- and 2-collector jobs: the learner's timers give U = {p['learner_updates_per_s']:.0f}"
            f" updates/s, {appetite}. One collector makes "
            f"{p['one_collector_steps_per_s']:,} steps/s on {p['one_collector_cpu_share']:.0%} of a core "
            f"({p['collector_cpu_us_per_step']:.0f} µs a step) and its data cost the learner "
            f"{p['learner_cpu_share_per_collector']:.1%} of a core more; the evaluator, the driver's own loop, Ray and "
            f"the shards take {p['fixed_cpu_share']:.0%} of one: the knee by CPU at {p['knee_by_cpu']:.1f} collectors, "
            f"so **predicted {p['knee']:.1f}**, and under 80% of linear from {p['below_linear_from']:.1f}; "
            + (
                f"**measured between {last} and {knee}** (the last count at 80% of linear or more and the first below)."
                if knee and last
                else f"**measured {knee}** (the first count below 80% of linear)."
                if knee
                else "no count fell below 80% of linear."
            ),
            "",
        ]
    return "\n".join(lines).rstrip()


BLOCKS = {"costs": costs, "appetite": appetite, "cluster": cluster_table, "remote": remote}


def render(doc: str, f: dict | None = None) -> str:
    """`doc` with every generated block rewritten from the bench results."""
    f = figures() if f is None else f
    for name, make in BLOCKS.items():
        pattern = re.compile(rf"(<!-- generated: {name} -->\n)(?:.*?\n)?(<!-- end: {name} -->)", re.S)
        if not pattern.search(doc):
            raise ValueError(f"docs/scaling.md has no generated block {name!r}")
        doc = pattern.sub(lambda m, make=make: m.group(1) + make(f) + "\n" + m.group(2), doc)
    return doc


if __name__ == "__main__":
    DOC.write_text(render(DOC.read_text()))
    print(f"-> {DOC}", file=sys.stderr)
