"""Writes docs/benchmarks.md from the JSON results in docs/bench-results/.

    python tests/bench/report.py        (run_all.py calls it last)

Each figure is a ratio against a baseline measured in the same benchmark run;
the targets are those of the benchmark issue.
"""

from __future__ import annotations

import json

import numpy as np
from common_bench import REPO, RESULTS

OUT = REPO / "docs" / "benchmarks.md"
# docs/benchmarks.md from this line to its end is written by hand (the figures in words, how to rerun
# them): a rerun keeps it as it is and writes the tables above it.
NOTES_MARK = "<!-- written by hand from here on: tests/bench/report.py keeps it as it is -->"
GAME_NAMES = {
    "breakout": "Breakout",
    "spaceinvaders": "Space Invaders",
    "freeway": "Freeway",
    "asterix": "Asterix",
    "seaquest": "Seaquest",
}

# The prose of the side-by-side benches' sections ({criterion}: the result's).
SOLVE_TIME = """\
## Time to solve CartPole-v1 (tests/bench/solve_time.py)

Criterion: {criterion}. qfleet: `qfleet train` with the default config, from the
command's start (Ray start-up included). SB3: DQN with the rl-zoo settings, screened every
2,500 env steps and confirmed the same way, evaluation time not counted (tests/bench/sb3_peer.py).
Seeds run in turn.
"""
MINATAR = """\
## MinAtar Breakout from pixels (tests/bench/minatar_bench.py)

Criterion: {criterion}. qfleet: `qfleet train tests/bench/configs/minatar-breakout-race.toml`, from the
command's start (Ray start-up included) to the start of the first evaluation at the target (evaluations
run beside training). Bare: tests/bench/bare_minatar.py, one process and one torch thread, the same small
CNN and settings, from its start to that evaluation's start, evaluation time excluded. Seeds in turn.
"""


def load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def fmt(value, digits: int = 1) -> str:
    if value is None:
        return "n/a"
    return f"{value:,.{digits}f}"


def at_most(value: float | None, limit: float) -> bool | None:
    """Whether a figure meets its target; None where there is no figure (the median run unsolved)."""
    return None if value is None else value <= limit


def collection_row(measure: str, result: dict) -> tuple:
    """The target row of a collection bench: one collector over Ray against the bare loop, 0.7 at least."""
    ratio = result["collection_ratio"]
    return (measure, fmt(ratio, 3), ">= 0.7", ratio >= 0.7)


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("yes" if ok else "**no**")


def machine_line(r: dict) -> str:
    m = r["machine"]
    libs = ", ".join(f"{k} {v}" for k, v in m.items() if k not in ("date", "cpu", "cores", "memory_gb", "python") and v)
    return f"{m['date']}; {m['cpu']}, {m['cores']} cores, {m['memory_gb']} GB; Python {m['python']}; {libs}"


def serving_table(result: dict) -> list[str]:
    """tests/bench/serve_bench.py's rows: qfleet serve over HTTP, then onnxruntime in process."""
    lines = [
        "| side | clients / threads | observations a call | calls/s | observations/s | p50 ms | p99 ms | errors |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["serve"]:
        lines.append(
            f"| qfleet serve, HTTP JSON | {r['clients']} | {r['per_call']} | {r['calls_per_s']:,.0f} | "
            f"{r['observations_per_s']:,.0f} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['errors']} |"
        )
    for r in result["onnxruntime"]:
        lines.append(
            f"| onnxruntime in process | {r['threads']} | {r['per_call']} | {r['calls_per_s']:,.0f} | "
            f"{r['observations_per_s']:,.0f} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | - |"
        )
    return lines


def serving_section(result: dict) -> list[str]:
    passes = result["replica_passes"]
    before, after = result["load_average_before"], result["load_average_after"]
    return [
        "## Serving (tests/bench/serve_bench.py)",
        "",
        f"`{result['command']}`, once, nothing else of the bench's own beside it; {machine_line(result)};",
        f"load average (1, 5, 15 min) {', '.join(map(str, before))} before and {', '.join(map(str, after))} after",
        "(what other users ran on the machine included). `qfleet serve` (one replica, the embedded Ray) on a",
        f"{result['env']} run's {result['policy']}; closed-loop clients in the bench's own process, each a",
        "thread with its own keep-alive connection, sharing the two cores with the server;",
        f"{result['seconds_per_row']:g} s a row; latency from the request's send to its answer's last byte;",
        "every answer checked. Then, in the same run with the server stopped, the policy exported to ONNX",
        "(`qfleet export RUN --format onnx`) in an onnxruntime InferenceSession (one intra-op thread),",
        "called in a loop.",
        "",
        *serving_table(result),
        "",
        f"The replica gathered {passes['requests']:,} requests into {passes['passes']:,} forward passes (at most"
        f" {passes['largest_pass_requests']} requests, {passes['largest_pass']:,} observations, in one).",
        "",
    ]


def side_by_side_section(result: dict, prose: str, peer: str, peer_name: str, time_key: str) -> list[str]:
    """A side-by-side bench's section: its prose, then its seeds, qfleet's run beside its peer's (time, env steps,
    updates), then the medians."""
    rows = [
        *prose.format(criterion=result["criterion"]).splitlines(),
        "",
        f"| seed | qfleet s | qfleet env steps | qfleet updates | {peer_name} s | {peer_name} env steps | {peer_name} updates |",
        "|---|---|---|---|---|---|---|",
    ]
    for q, p in zip(result["qfleet_runs"], result[f"{peer}_runs"]):
        rows.append(
            f"| {q['seed']} | {fmt(q[time_key])} | {q['env_steps']:,} | {q['learner_updates']:,} "
            f"| {fmt(p[time_key])} | {p['env_steps']:,} | {p['updates']:,} |"
        )
    medians = f"qfleet {fmt(result['qfleet_median_s'])} s, {peer_name} {fmt(result[f'{peer}_median_s'])} s"
    return [*rows, "", f"Medians: {medians}, ratio {fmt(result['ratio'], 3)}.", ""]


def _score_cell(agg: dict | None, bold: bool = False) -> str:
    """A seeds' aggregate of minatar_levels.json as a cell: the mean (bold for the last mark), and over three
    seeds or more the interquartile mean with its 95% interval."""
    if not agg:
        return "n/a"
    cell = f"**{agg['mean']:.2f}**" if bold else f"{agg['mean']:.2f}"
    if "iqm" in agg:
        cell += f" (IQM {agg['iqm']:.2f}, 95% CI {agg['ci95'][0]:.2f}-{agg['ci95'][1]:.2f})"
    return cell


def _run_columns(g: dict) -> str:
    """A game's seeds, frames and updates cells, run by run."""
    frames = ", ".join(f"{r['frames'] / 1e6:.2f}M" for r in g["runs"])
    updates = ", ".join(f"{r['updates'] / 1e3:.0f}k" for r in g["runs"])
    return f"{len(g['runs'])} | {frames} | {updates}"


def levels_table(levels: dict) -> list[str]:
    """One row per game: the paper's level, qfleet's epsilon-0.1 score at each mark, frames and updates done."""
    marks = sorted(
        {m for g in levels["games"].values() for r in g["runs"] for m in r["scores"]}, key=lambda m: float(m[:-3])
    )
    head = " | ".join(f"qfleet at {m[:-3]} min" for m in marks)
    rows = [
        f"| game | paper's DQN (5M frames) | {head} | seeds | frames | updates |",
        "|---|---|" + "---|" * len(marks) + "---|---|---|",
    ]
    for g in levels["games"].values():
        cells = [_score_cell(g.get(f"epsilon_0.1_at_{m}"), bold=m == marks[-1]) for m in marks]
        rows.append(f"| {g['env_id']} | {g['paper_level']:g} | {' | '.join(cells)} | {_run_columns(g)} |")
    return rows


def tier_table(levels: dict, key: str) -> list[str]:
    """A longer tier's rows (minatar_levels.py --minutes M): its last policy at epsilon 0.1 (the paper's
    measure), 0.01 (Revisiting Rainbow's) and greedy, against both papers' levels."""
    minutes = key.removeprefix("games_").removesuffix("min")
    rows = []
    for g in levels[key].values():
        cells = [_score_cell(g.get(f"{m}_at_{minutes}min")) for m in ("epsilon_0.1", "epsilon_0.01", "greedy")]
        cells[0] = f"**{cells[0]}**"
        rows.append(
            f"| {g['env_id']} | {g['paper_level']:g} | {g.get('rainbow_10m_epsilon_0.01', 'n/a')} "
            f"| {' | '.join(cells)} | {_run_columns(g)} |"
        )
    return [
        f"The {minutes}-minute tier (`minatar_levels.py --minutes {minutes}`): the best policy at the end over 100",
        "fresh episodes at the paper's epsilon 0.1, at Revisiting Rainbow's 0.01 (Obando-Ceron & Castro 2021, their",
        "MinAtar figures at 10M frames, read off the plots) and greedily.",
        "",
        f"| game | paper's DQN (5M frames, epsilon 0.1) | Revisiting Rainbow (10M frames, epsilon 0.01) "
        f"| qfleet at {minutes} min, epsilon 0.1 | epsilon 0.01 | greedy | seeds | frames | updates |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def variants_table(levels: dict) -> list[str]:
    """A learner component's bench rows: the same game, minutes and seeds with and without it."""
    rows = []
    for game, variants in levels.get("variants", {}).items():
        for name, v in variants.items():

            def score(side, key, v=v):
                values = [
                    r["scores"][f"{v['minutes']:g}min"][key]["mean"]
                    for r in v[side]
                    if r["scores"].get(f"{v['minutes']:g}min", {}).get(key)
                ]
                return f"{np.mean(values):.2f}" if values else "n/a"

            seeds = ", ".join(str(r["seed"]) for r in v["with"])
            for side in ("without", "with"):
                updates = ", ".join(f"{r['updates'] / 1e3:.0f}k" for r in v[side])
                run = f"with `{' '.join(v['overrides'])}`" if side == "with" else "without"
                rows.append(
                    f"| {GAME_NAMES.get(game, game)} | {v['minutes']:g} | {name} | {run} "
                    f"| {score(side, 'epsilon_0.1')} | {score(side, 'greedy')} | {seeds} | {updates} |"
                )
    if not rows:
        return []
    return [
        "Learner components, each against its absence: the same config, game, minutes and seeds, one run after the",
        "other (`minatar_levels.py --variant NAME --set ...`); the final policy scored over 100 fresh episodes.",
        "",
        "| game | minutes | component | run | epsilon 0.1 | greedy | seeds | updates |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def levels_section(levels: dict) -> list[str]:
    return [
        "## MinAtar against the paper's DQN levels (tests/bench/minatar_levels.py)",
        "",
        "Each game's config (deploy/configs/minatar-GAME.toml) trained for its minutes of wall clock from the",
        "command's start (Ray's start-up included) on these 2 cores, one run at a time; its best policy at each",
        "mark scored over 100 fresh episodes (seeds 10000-10099) at epsilon 0.1, the paper's measure (Young & Tian",
        "2019: DQN after 5M frames, which samples 32 transitions per frame; the configs here sample 8). Curves:",
        "docs/minatar.png.",
        "",
        *levels_table(levels),
        "",
        *(line for key in sorted(k for k in levels if k.startswith("games_")) for line in tier_table(levels, key)),
        *variants_table(levels),
    ]


def hand_written() -> list[str]:
    """The doc's hand-written part (NOTES_MARK to the end) as it is now, to follow the tables."""
    text = OUT.read_text() if OUT.exists() else ""
    return [text[text.index(NOTES_MARK) :].rstrip("\n"), ""] if NOTES_MARK in text else []


def _component_rows(coll, learn, replay) -> list[tuple]:
    """(measure, measured, target, met) of the components' benches: collection, learner, replay."""
    rows: list[tuple] = []
    if coll:
        rows.append(collection_row("Collection: env steps/s of one collector over Ray / bare loop", coll))
        share = coll["transport_share_of_step"]
        rows.append(
            (
                "Ray transport CPU per transition / collector CPU per env step",
                f"{100 * share:.1f}%",
                "< 5%",
                share < 0.05,
            )
        )
    if learn:
        rows.append(
            ("Learner: updates/s over Ray / bare torch loop", fmt(learn["ratio"], 3), ">= 0.8", learn["ratio"] >= 0.8)
        )
    if replay:
        med = replay["sample_shard_prioritized"]["median_ms"]
        rows.append(
            ("Shard in process: prioritized sample of 256 from 1M, median", f"{med:.2f} ms", "< 1 ms", med < 1.0)
        )
        ins = replay["insert_per_s_shard_prioritized"]
        rows.append(
            ("Shard in process: prioritized inserts, chunks of 256", f"{ins / 1e6:.2f}M/s", ">= 1M/s", ins >= 1e6)
        )
    return rows


def _run_rows(solve, minatar, pong) -> list[tuple]:
    """(measure, measured, target, met) of the benches that train: CartPole's solve, MinAtar's race, Pong."""
    rows: list[tuple] = []
    if solve:
        ratio, peak = solve["ratio"], solve["peak_rss_mb"]
        rows.append(("Time to solve CartPole-v1, median: qfleet / SB3", fmt(ratio, 3), "<= 0.35", at_most(ratio, 0.35)))
        rows.append(
            (
                "Peak memory of the default job's process tree, RSS summed",
                f"{peak:,.0f} MB",
                "<= 1,200 MB",
                peak <= 1200,
            )
        )
        if "peak_pss_mb" in solve:
            rows.append(
                ("The same, PSS summed (shared pages counted once)", f"{solve['peak_pss_mb']:,.0f} MB", "", None)
            )
    if minatar:
        ratio, median = minatar["ratio"], minatar["qfleet_median_s"]
        measure = "MinAtar Breakout to a greedy 5"
        rows.append(
            (
                f"{measure}, median: qfleet / bare single-process DQN",
                fmt(ratio, 3),
                "<= 0.6 (goal)",
                at_most(ratio, 0.6),
            )
        )
        rows.append((f"{measure}, qfleet median", f"{fmt(median)} s", "<= 180 s", at_most(median, 180)))
    if pong:
        rows.append(
            collection_row("Pong collection: one collector over Ray / bare loop (same env, same torch forward)", pong)
        )
        for run in pong["budget_runs"]:
            limit = 1024 if run["compression"] == "lz4" else 7.5 * 1024
            rows.append(
                (
                    f"Pong replay bytes per stored transition, frames {run['compression']}",
                    f"{run['replay_bytes_per_transition']:,.0f} B",
                    f"<= {limit:,.0f} B",
                    run["replay_bytes_per_transition"] <= limit,
                )
            )
    return rows


def targets_section(coll, learn, replay, solve, minatar, pong) -> list[str]:
    """The table of every measure against its target, for the results there are."""
    rows = _component_rows(coll, learn, replay) + _run_rows(solve, minatar, pong)
    lines = ["## Targets", "", "| measure | measured | target | met |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {verdict(ok)} |" for a, b, c, ok in rows]
    lines.append("")
    return lines


def pixels_section(pixels: dict) -> list[str]:
    """The pixel grid world's seeds on a busy machine (pixel_gridworld.json)."""
    lines: list[str] = []
    beside = f"each beside `qfleet {pixels['beside']}`" if pixels.get("beside") else "nothing else running"
    lines += [
        "## The pixel grid world on a busy machine (tests/bench/pixel_gridworld.py)",
        "",
        f"`qfleet train {pixels['config']} --set run.seed=S`, seeds in turn, {beside}.",
        "Solved: q_error (max |Q - Q*|) below the config's target with the greedy policy optimal everywhere,",
        "within its run.max_wall_s.",
        "",
        "| seed | solved at s | learner updates | q_error at the run's end |",
        "|---|---|---|---|",
    ]
    for r in pixels["runs"]:
        lines.append(
            f"| {r['seed']} | {fmt(r['time_to_solve_s']) if r['solved'] else 'unsolved'} | {r['learner_updates']:,} | {fmt(r['q_error'], 3)} |"
        )
    lines += [
        "",
        f"{pixels['solved']} of {len(pixels['runs'])} solved; median {fmt(pixels['median_time_to_solve_s'])} s.",
        "",
    ]
    return lines


def collection_section(coll: dict) -> list[str]:
    """Collection, transport and scaling (collection.json)."""
    lines = [
        "## Collection, transport and scaling (tests/bench/collection_bench.py)",
        "",
        f"CartPole-v1, {coll['envs_per_collector']} copies per collector, network {coll['network']}, chunks of {coll['chunk_size']},",
        "no learner and no rate limiter. One collector into one shard over Ray against the bare loop (the same",
        "vector env and NumPy forward pass in one process, one BLAS thread as in a Ray worker), in alternating",
        f"slices of 1.5 s (the collector's loop stopped while the bare loop runs), {len(coll['collection_ratios'])} repeats of 5 slices each.",
        f"Bare: {', '.join(fmt(v, 0) for v in coll['bare_env_steps_per_s'])} env steps/s; qfleet: "
        f"{', '.join(fmt(v, 0) for v in coll['qfleet_env_steps_per_s'])}; ratios {', '.join(fmt(v, 3) for v in coll['collection_ratios'])}"
        f" (median {fmt(coll['collection_ratio'], 3)}).",
        "",
        "",
        "Scaling: one run of each topology (the first row too), not paired with a bare run.",
        "",
        "| collectors | shards | env steps/s | collector CPU us/step | shard CPU us/item |",
        "|---|---|---|---|---|",
    ]
    for r in coll["scaling"]:
        lines.append(
            f"| {r['collectors']} | {r['shards']} | {fmt(r['env_steps_per_s'], 0)} | {r['collector_cpu_us_per_step']:.2f} | {r['shard_cpu_us_per_item']:.2f} |"
        )
    lines += [
        "",
        "Transport's share of a collector step, per repeat: Ray's cost per transition measured directly",
        "(pre-built chunks of the default size handed to the sharded sink and a live shard: the sender's CPU with",
        "Ray's threads plus the shard's CPU, less what the same inserts cost a shard in process), in slices",
        "alternating with the collector's own CPU per env step in this process (collect() only).",
        f"Per repeat: transport {', '.join(fmt(v, 3) for v in coll['transport_us_per_transition'])} us against a step of",
        f"{', '.join(fmt(v, 2) for v in coll['inprocess_collector_cpu_us_per_step'])} us; shares "
        f"{', '.join(f'{100 * v:.1f}%' for v in coll['transport_shares'])} (median used).",
        "Transport by shard count, measured once at the end (in-process store cost "
        f"{coll['shard_store_cpu_us_per_item']:.2f} us per item subtracted):",
        "",
        "| shards | sender us/transition | shards us/transition | total us/transition |",
        "|---|---|---|---|",
    ]
    for t in coll["transport"]:
        lines.append(f"| {t['shards']} | {t['sender_us']:.3f} | {t['shard_us']:.3f} | {t['total_us']:.3f} |")
    lines += ["", "Two cores: past one collector and one shard, more processes share the same two cores.", ""]
    return lines


def learner_section(learn: dict) -> list[str]:
    """The learner over Ray against a bare torch loop (learner.json)."""
    return [
        "## Learner (tests/bench/learner_bench.py)",
        "",
        f"Network {learn['network']}, batch {learn['batch_size']}, fused Adam, gradient clip, double DQN.",
        f"Over Ray, sampling from a live shard with prefetch: {', '.join(fmt(v) for v in learn['qfleet_updates_per_s'])} updates/s,",
        "each run between two runs of a bare torch loop (one thread, batches from tensors in memory):",
        f"{', '.join(fmt(v) for v in learn['bare_updates_per_s'])} updates/s. Ratios {', '.join(fmt(v, 3) for v in learn['ratios'])},",
        f"median {fmt(learn['ratio'], 3)}.",
        "The same runs against qfleet's own update (Learner.step, hand-written backward) on minibatches",
        f"from memory, no Ray: {', '.join(fmt(v) for v in learn['same_update_updates_per_s'])} updates/s, "
        f"ratios {', '.join(fmt(v, 3) for v in learn['same_update_ratios'])}, median {fmt(learn['same_update_ratio'], 3)}"
        " (what sampling over Ray costs the learner).",
        "Learner phase means of the median run (ms): "
        + ", ".join(
            f"{k.removeprefix('timers/').removesuffix('_ms')} {v}" for k, v in learn["qfleet_timers_ms"].items()
        )
        + ".",
        "",
    ]


def updates_section(updates: dict) -> list[str]:
    """Learner updates/s in full MinAtar jobs, the config against variants (minatar_updates.json)."""
    lines = [
        "## Learner updates/s in a full MinAtar job (tests/bench/minatar_updates.py)",
        "",
        "Each game's config (batch 128, its CNN) as a whole 2-core job, then each variant, then the config again;",
        "steady rates past the first 1,000 updates; a variant's ratio is over the mean of the two config runs.",
        "CPU is seconds per second by process (the driver hosts the learner thread).",
        "",
        "| game | job | updates/s | ratio | update (ms) | env steps/s | CPU by process |",
        "|---|---|---|---|---|---|---|",
    ]
    for game, g in updates["games"].items():
        own = g.get("config_learner", {})
        config = "config" + "".join(f", {k} {v}" for k, v in own.items())  # the config's own, as it ran
        jobs = [(config, b, None) for b in g["config"][:1]]
        jobs += [(name, v, v["ratio"]) for name, v in g["variants"].items()]
        jobs += [("config again", b, None) for b in g["config"][1:]]
        for name, job, ratio in jobs:
            cpu = ", ".join(f"{role} {share:.2f}" for role, share in job["cpu_share"].items())
            lines.append(
                f"| {game} ({fmt(g['minutes'], 0)} min) | {name} | {fmt(job['updates_per_s'])} | "
                f"{fmt(ratio, 2) + 'x' if ratio is not None else ''} | {fmt(job['update_ms'], 2)} | "
                f"{fmt(job['env_steps_per_s'], 0)} | {cpu} |"
            )
    return [*lines, ""]


def replay_section(replay: dict) -> list[str]:
    """The replay shard in process (replay.json)."""
    return [
        "## Replay shard in process (tests/bench/replay_bench.py)",
        "",
        f"Capacity {replay['capacity']:,}, inserts in chunks of {replay['chunk']}, samples of {replay['sample']}.",
        "",
        "| | inserts/s | sample median ms | sample p99 ms |",
        "|---|---|---|---|",
        f"| bare NumPy ring | {replay['insert_per_s_bare_ring'] / 1e6:.2f}M | {replay['sample_bare_ring']['median_ms']:.3f} | {replay['sample_bare_ring']['p99_ms']:.3f} |",
        f"| shard, prioritized | {replay['insert_per_s_shard_prioritized'] / 1e6:.2f}M | {replay['sample_shard_prioritized']['median_ms']:.3f} | {replay['sample_shard_prioritized']['p99_ms']:.3f} |",
        f"| shard, uniform | {replay['insert_per_s_shard_uniform'] / 1e6:.2f}M | {replay['sample_shard_uniform']['median_ms']:.3f} | {replay['sample_shard_uniform']['p99_ms']:.3f} |",
        "",
    ]


def pong_section(pong: dict) -> list[str]:
    """Pong's collection and budget runs on this CPU (pong.json)."""
    lines = [
        "## Pong on this CPU (tests/bench/pong_bench.py)",
        "",
        "Collection: one collector of deploy/configs/pong.toml (8 AtariVectorEnv copies, 4 stacked frames, Nature CNN",
        "inference in one torch thread, lz4 frames, chunks over Ray) into a live shard, against a bare loop of the",
        "same vector env and forward pass, alternating in slices of 2 s: ratios "
        f"{', '.join(fmt(r['ratio'], 3) for r in pong['collection'])} (median {fmt(pong['collection_ratio'], 3)}); bare "
        f"{', '.join(fmt(r['bare_env_steps_per_s'], 0) for r in pong['collection'])} env steps/s.",
        "",
        "Budget runs of `qfleet train deploy/configs/pong.toml --set run.max_wall_s=...` (learning Pong needs a GPU):",
        "",
        "| frames | wall s | stop | env steps/s | updates/s | replay items | bytes per transition | peak RSS MB | peak PSS MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in pong["budget_runs"]:
        lines.append(
            f"| {r['compression']} | {r['wall_s']} | {r['stop_reason']} | {fmt(r['env_steps_per_s'], 0)} | "
            f"{fmt(r['updates_per_s'], 1)} | {r['replay_items']:,} | {r['replay_bytes_per_transition']:,.0f} | "
            f"{fmt(r['peak_rss_mb'], 0)} | {fmt(r['peak_pss_mb'], 0)} |"
        )
    lines.append("")
    return lines


def soak_section(soak: dict) -> list[str]:
    """The soak's memory over a long run (soak.json)."""
    lines: list[str] = []
    stale = "default_config" not in soak
    lines += [
        "## Soak (tests/bench/soak.py)",
        "",
        *(
            [
                "Recorded with an earlier default topology (2 collectors of 8 copies, an evaluator actor);",
                "rerun `python tests/bench/soak.py` for the current one.",
                "",
            ]
            if stale
            else []
        ),
        f"{soak['seconds']:.0f} s of the default job with an unreachable target: {soak['env_steps']:,} env steps,",
        f"{soak['learner_updates']:,} updates. Process-tree memory {fmt(soak['first_mb'])} MB at the first sample",
        f"after start-up, {fmt(soak['last_mb'])} MB at the end, peak {fmt(soak['peak_mb'])} MB.",
        "",
    ]
    return lines


def main() -> None:
    coll, learn, replay, solve, soak = (load(n) for n in ("collection", "learner", "replay", "solve_time", "soak"))
    minatar, pong, levels_run = load("minatar"), load("pong"), load("minatar_levels")
    updates_run = load("minatar_updates")
    lines = [
        "# Benchmarks",
        "",
        "Generated by `make bench` (tests/bench/run_all.py, then tests/bench/report.py) from",
        "docs/bench-results/*.json. Every ratio compares against a baseline measured in the",
        "same benchmark run, on the same machine, one after the other. The last sections",
        "([How fast](#how-fast): the figures in words; [Running the benchmarks](#running-the-benchmarks))",
        "are written by hand; report.py keeps them as they are.",
        "",
    ]
    machines = {
        machine_line(r)
        for r in (coll, learn, replay, solve, soak, minatar, pong, levels_run, updates_run)
        if r and "machine" in r
    }
    lines += ["Machines and versions, one line per benchmark day:", "", *(f"- {m}" for m in sorted(machines)), ""]

    lines += targets_section(coll, learn, replay, solve, minatar, pong)

    if solve:
        lines += side_by_side_section(solve, SOLVE_TIME, "sb3", "SB3", "time_to_solve_s")

    pixels = load("pixel_gridworld")
    if pixels:
        lines += pixels_section(pixels)

    if coll:
        lines += collection_section(coll)
    if learn:
        lines += learner_section(learn)
    if replay:
        lines += replay_section(replay)

    if minatar:
        lines += side_by_side_section(minatar, MINATAR, "bare", "bare", "time_to_target_s")

    levels = load("minatar_levels")
    if levels and levels.get("games"):
        lines += levels_section(levels)

    if updates_run and updates_run.get("games"):
        lines += updates_section(updates_run)

    if pong:
        lines += pong_section(pong)

    serving = load("serve")
    if serving:
        lines += serving_section(serving)

    if soak:
        lines += soak_section(soak)
    OUT.write_text("\n".join(lines + hand_written()))
    print(f"-> {OUT}")


if __name__ == "__main__":
    main()
