"""MinAtar's five games against the MinAtar paper's DQN levels, in minutes of wall clock on 2 cores.

    python tests/bench/minatar_levels.py [--game breakout ...] [--minutes 20] [--seeds 0 1 2] [--marks 5 10] [--figure-only]
    python tests/bench/minatar_levels.py --game seaquest --minutes 60      # the 60-minute tier
    python tests/bench/minatar_levels.py --game asterix --minutes 5 --variant qr-dqn --set learner.quantiles=32

For each game and seed, in turn: `qfleet train deploy/configs/minatar-GAME.toml
--set run.seed=S --set run.max_wall_s=60*MINUTES` as its own process, timed
from the command's start (Ray's start-up included). At 5 and 10 minutes (and
at the end) the run directory's best policy and latest checkpoint are copied
aside; once the run has ended each copy is scored as the literature does:
`qfleet eval --episodes 100 --seed 10000` at the run's own run.eval_epsilon
(eval's default; every MinAtar config sets 0.1, the paper's measure: the
return averaged over episodes at epsilon 0.1, and a config that does not is
refused before it trains) and greedily. The best policy a run keeps was
chosen at that epsilon too (its confirmations play it).
Seeds default to 0, 1, 2 for Breakout and 0 for the other games; where a game
has three or more seeds the interquartile mean and a 95% bootstrap interval
(scipy.stats.bootstrap) of the epsilon-0.1 scores are reported too.

The paper's levels (Young & Tian 2019, DQN after 5M frames, 30 seeds):
Breakout 10, Space Invaders 45, Freeway 50, Asterix 17, Seaquest 20.

A learner component's effect (`--variant NAME --set KEY=VALUE ...`): the
game's config with and without the overrides, the same minutes and seeds,
run one after the other; both scored as above, recorded under "variants"
(the five games' own results are left as they are).

The 60-minute tier (`--minutes 60`, marks at 5, 10, 20 and 40 minutes) is
recorded beside the 20-minute results, not over them ("games_60min"), and its
last policy is scored at epsilon 0.01 too: the measure of Revisiting Rainbow
(Obando-Ceron & Castro 2021), whose MinAtar figures at 10M frames it is set
against. Any other --minutes is a tier of its own the same way.

Results: docs/bench-results/minatar_levels.json (merged game by game and
seed by seed, so a game or one seed can be run again alone; each run records
its config's hash, and runs of a config other than the one now shipped are
kept under "superseded", out of the table) and docs/minatar.png (five panels: the
screening evaluations of every run against minutes and against frames (at the run's eval_epsilon, its
`curve_epsilon`; runs recorded before the configs set it have none: greedy), the epsilon-0.1 scores at
5/10/20 minutes as points, the paper's level as a line).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common_bench import REPO, RESULTS, machine, minatar_config

from common.config import load, to_toml
from deploy.rundir.layout import CONFIG_FILE

GAMES = {  # game -> (env id, the paper's DQN level at 5M frames)
    "breakout": ("MinAtar/Breakout-v1", 10.0),
    "spaceinvaders": ("MinAtar/SpaceInvaders-v1", 45.0),
    "freeway": ("MinAtar/Freeway-v1", 50.0),
    "asterix": ("MinAtar/Asterix-v1", 17.0),
    "seaquest": ("MinAtar/Seaquest-v1", 20.0),
}
# Minutes at which the policy is copied aside (those before the run's end; and at the end).
MARKS_MIN = (5.0, 10.0, 20.0, 40.0)
MAIN_MINUTES = 20.0  # the five games' own tier: "games" in the results; any other is "games_<M>min"
# Revisiting Rainbow (Obando-Ceron & Castro 2021), its MinAtar figures at 10M frames, training returns at
# epsilon 0.01, read off its plots: the levels the 60-minute tier is set against (Rainbow; DQN is lower).
RAINBOW_10M = {
    "breakout": "about 13",
    "spaceinvaders": "about 92-99",
    "freeway": "about 61",
    "asterix": "about 49-55",
    "seaquest": "about 34",
}
RAINBOW_EPSILON = 0.01
EVAL_EPISODES, EVAL_SEED, PAPER_EPSILON = 100, 10_000, 0.1
RESULT_FILE = RESULTS / "minatar_levels.json"
FIGURE = REPO / "docs" / "minatar.png"


def copy_aside(run_dir: Path, dest: Path) -> bool:
    """The run's config, best policy and latest checkpoint as a run directory
    `qfleet eval` reads (checkpoint files are replaced as the run goes on)."""
    if not (run_dir / CONFIG_FILE).exists():
        return False
    dest.mkdir(parents=True)
    shutil.copy2(run_dir / CONFIG_FILE, dest / CONFIG_FILE)
    for name in ("best-policy.msgpack",):
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, dest / name)
    for _ in range(5):  # the checkpoint may be replaced while we copy: try again
        try:
            shutil.copytree(run_dir / "checkpoint", dest / "checkpoint", dirs_exist_ok=True)
            for f in (dest / "checkpoint").glob("learner-*.msgpack"):
                if (
                    not (run_dir / "checkpoint" / f.name).exists()
                    and len(list((dest / "checkpoint").glob("learner-*"))) > 1
                ):
                    f.unlink()
            return True
        except (OSError, shutil.Error):
            shutil.rmtree(dest / "checkpoint", ignore_errors=True)
            time.sleep(0.5)
    return True


def run_measure(game: str, overrides: tuple[str, ...]) -> float:
    """The epsilon the game's runs are judged by (run.eval_epsilon, with the
    overrides); the paper's 0.1, or the bench's epsilon-0.1 columns would lie."""
    epsilon = load(minatar_config(game), list(overrides)).run.eval_epsilon
    if epsilon != PAPER_EPSILON:
        raise SystemExit(f"{minatar_config(game)}: run.eval_epsilon is {epsilon:g}, not the paper's {PAPER_EPSILON:g}")
    return epsilon


def score(run_dir: Path, epsilon: float | None, latest: bool = False) -> dict | None:
    """`qfleet eval` of the run's best policy (latest: its latest checkpoint)
    at `epsilon`, or at the run's own run.eval_epsilon where None (eval's default)."""
    cmd = [
        sys.executable,
        "-m",
        "deploy.cli",
        "eval",
        str(run_dir),
        "--episodes",
        str(EVAL_EPISODES),
        "--seed",
        str(EVAL_SEED),
        *(["--epsilon", str(epsilon)] if epsilon is not None else []),
        "--json",
        *(["--latest"] if latest else []),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if out.returncode != 0:
        print(f"  eval of {run_dir} failed: {out.stderr.strip()[-300:]}", flush=True)
        return None
    r = json.loads(out.stdout)
    return {
        "mean": round(r["mean"], 3),
        "std": round(r["std"], 3),
        "epsilon": r["epsilon"],
        "policy": r["policy"],
        "updates": r["updates"],
    }


def curve(run_dir: Path, start: float) -> list[list[float]]:
    """[minutes from the command's start, env steps, screening mean at the run's eval_epsilon] of every evaluation."""
    points, last_steps = [], 0
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        last_steps = row.get("step", last_steps)
        if "charts/eval_return" in row:
            points.append([round((row["time"] - start) / 60.0, 3), int(row["step"]), row["charts/eval_return"]])
    return points


def _run_with_copies(cmd: list[str], run_dir: Path, name: Path, start: float, marks: list[float]) -> None:
    """Run cmd (its output into NAME.log), copying the run directory aside to NAME-at-Mmin at each mark."""
    log = open(f"{name}.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    pending = list(marks)
    while proc.poll() is None:
        if pending and time.time() - start >= pending[0] * 60.0:
            copy_aside(run_dir, Path(f"{name}-at-{pending.pop(0):g}min"))
        time.sleep(0.5)
    log.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}; see {log.name}")


def config_hash(game: str) -> str:
    """The game's config as shipped (its includes merged; a run's seed and minutes are overrides on it), hashed:
    a run of another config is not averaged with this one's."""
    return hashlib.sha256(to_toml(load(minatar_config(game))).encode()).hexdigest()[:16]


def tier_key(minutes: float) -> str:
    """Where a tier's runs are kept in the results: the 20-minute one is the five games' own."""
    return "games" if minutes == MAIN_MINUTES else f"games_{minutes:g}min"


def _scores(run_dir: Path, name: Path, marks: list[float], minutes: float) -> dict:
    """The scores at each mark's copy and at the end: at epsilon 0.1 and greedily (100 episodes each); a
    longer tier's last policy at Revisiting Rainbow's epsilon 0.01 too."""
    scores: dict = {}
    for m in [*marks, minutes]:
        where = run_dir if m == minutes else Path(f"{name}-at-{m:g}min")
        if m > minutes or not where.exists():
            continue
        scores[f"{m:g}min"] = {
            "epsilon_0.1": score(where, None),  # the run's own measure: run_measure made sure it is 0.1
            "greedy": score(where, 0.0),
            **({"latest_epsilon_0.1": score(where, None, latest=True)} if m == minutes else {}),
            **({"epsilon_0.01": score(where, RAINBOW_EPSILON)} if m == minutes != MAIN_MINUTES else {}),
        }
    return scores


def train(
    game: str,
    seed: int,
    minutes: float,
    work: Path,
    marks: tuple[float, ...] = MARKS_MIN,
    overrides: tuple[str, ...] = (),
    label: str = "",
) -> dict:
    run_dir = work / f"{game}{label}-{seed}"
    epsilon = run_measure(game, overrides)  # before 20 minutes are spent on a run the columns would misname
    shipped = config_hash(game)  # the config the run starts from
    cmd = [
        sys.executable,
        "-m",
        "deploy.cli",
        "train",
        str(minatar_config(game)),
        "--out",
        str(run_dir),
        "--set",
        f"run.seed={seed}",
        "--set",
        f"run.max_wall_s={minutes * 60.0}",
        *(a for o in overrides for a in ("--set", o)),
    ]
    start = time.time()
    marks = sorted(m for m in marks if m < minutes)
    _run_with_copies(cmd, run_dir, work / f"{game}{label}-{seed}", start, marks)
    summary = json.loads((run_dir / "summary.json").read_text())
    scores = _scores(run_dir, work / f"{game}{label}-{seed}", marks, minutes)
    return {
        "seed": seed,
        "minutes": minutes,
        "config_hash": shipped,
        "scores": scores,
        "curve": curve(run_dir, start),
        "curve_epsilon": epsilon,
        "env_steps": summary["env_steps"] if not summary["solved"] else None,
        "frames": _final_counter(run_dir, "step"),
        "updates": _final_counter(run_dir, "charts/learner_updates"),
        "wall_s": summary["wall_s"],
        "peak_rss_mb": summary["peak_rss_mb"],
        "best_policy": summary["best_policy"],
        "solved": summary["solved"],
        "time_to_solve_s": summary["time_to_solve_s"],
    }


def _final_counter(run_dir: Path, key: str) -> int:
    value = 0
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        value = row.get(key, value)
    return int(value)


def interval(values: list[float]) -> dict:
    """Interquartile mean and its 95% bootstrap interval (rliable's measure for few seeds)."""
    from scipy import stats

    x = np.asarray(values, float)
    iqm = float(stats.trim_mean(x, 0.25))
    if len(x) < 3 or np.ptp(x) == 0:
        return {"iqm": iqm, "ci95": [iqm, iqm]}
    boot = stats.bootstrap(
        (x,),
        lambda a, axis: stats.trim_mean(a, 0.25, axis=axis),
        confidence_level=0.95,
        n_resamples=2000,
        method="percentile",
        random_state=0,
    )
    return {"iqm": iqm, "ci95": [float(boot.confidence_interval.low), float(boot.confidence_interval.high)]}


def aggregate(game: str, runs: list[dict]) -> dict:
    env_id, level = GAMES[game]
    out = {
        "env_id": env_id,
        "paper_level": level,
        "rainbow_10m_epsilon_0.01": RAINBOW_10M[game],
        "config": str(minatar_config(game).relative_to(REPO)),
        "runs": runs,
    }
    for mark in {k for r in runs for k in r["scores"]}:
        for measure in ("epsilon_0.1", "greedy", "epsilon_0.01"):
            values = [r["scores"][mark][measure]["mean"] for r in runs if r["scores"].get(mark, {}).get(measure)]
            if values:
                key = f"{measure}_at_{mark}"
                out[key] = {"mean": float(np.mean(values)), "seeds": len(values)}
                if len(values) >= 3:
                    out[key] |= interval(values)
    return out


def _draw_game(ax, g: dict, longer: list[dict] = ()) -> None:
    """One game's panel: each run's curve and scores (the 20-minute tier's, then any longer tier's, dashed),
    the paper's level, the frames axis of the first seed."""
    runs = [(run, "") for run in g["runs"]] + [(run, f", {run['minutes']:g} min") for run in longer]
    for i, (run, tier) in enumerate(runs):
        c = np.asarray(run["curve"], float)
        colour = f"C{i}"
        if len(c):
            at = run.get("curve_epsilon", 0.0)  # a run recorded before the configs set eval_epsilon: greedy
            how = "greedy" if at == 0 else f"ε = {at:g}"
            ax.plot(
                c[:, 0],
                c[:, 2],
                lw=1.0,
                alpha=0.85,
                color=colour,
                ls="--" if tier else "-",
                label=f"seed {run['seed']}{tier}: {how}, 20 episodes",
            )
        pts = sorted(
            (float(m[:-3]), s["epsilon_0.1"]["mean"]) for m, s in run["scores"].items() if s.get("epsilon_0.1")
        )
        if pts:
            ax.plot(
                *zip(*pts),
                "o",
                ms=6,
                color=colour,
                markeredgecolor="black",
                label=f"seed {run['seed']}{tier}: ε = 0.1, 100 episodes",
            )
    ax.axhline(g["paper_level"], color="black", ls="--", lw=1.2, label="the paper's DQN at 5M frames (ε = 0.1)")
    first = np.asarray(g["runs"][0]["curve"], float)
    _frames_axis(ax, first)
    ax.set_xlabel("wall clock (minutes, 2 CPU cores)")
    ax.set_ylabel("return per episode")
    ax.set_title(g["env_id"].split("/")[1].removesuffix("-v1"), fontsize=12, pad=26)
    ax.grid(alpha=0.3)
    ends = [float(np.asarray(r["curve"], float)[-1, 0]) for r, _ in runs if len(r["curve"])]
    ax.set_xlim(0, max([MAIN_MINUTES, *ends]) + 0.7)  # room for the last points
    ax.set_ylim(bottom=0)


def _frames_axis(ax, first: np.ndarray) -> None:
    """The top axis: minutes <-> frames of the first seed's run (its curve; monotone in time)."""
    if len(first) <= 1:
        return
    t, frames = np.concatenate([[0.0], first[:, 0]]), np.concatenate([[0.0], first[:, 1] / 1e6])
    top = ax.secondary_xaxis(
        "top",
        functions=(
            lambda m, t=t, f=frames: np.interp(m, t, f),  # bound now:
            lambda x, t=t, f=frames: np.interp(x, f, t),
        ),
    )  # one mapping a game
    # Ticks only inside the frames reached: past the last one the mapping is flat, and two labels would meet.
    from matplotlib.ticker import MaxNLocator

    top.set_xticks([v for v in MaxNLocator(5).tick_values(0.0, frames[-1]) if 0.0 <= v <= frames[-1]])
    top.set_xlabel("frames (millions)", fontsize=9)


def figure(results: dict, path: Path = FIGURE) -> None:
    """One panel per game, as the paper's figure: the screening evaluations
    (20 episodes, at the run's curve_epsilon) of each run against wall-clock minutes (bottom
    axis) and frames (top axis, the first seed's), the epsilon-0.1 scores
    over 100 episodes as points, the paper's level as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    games = [g for g in GAMES if g in results["games"]]
    tiers = [k for k in results if k.startswith("games_")]
    fig, axes = plt.subplots(1, len(games), figsize=(max(6.0, 3.9 * len(games)), 4.4), squeeze=False)
    for ax, game in zip(axes[0], games):
        _draw_game(ax, results["games"][game], [r for k in tiers for r in results[k].get(game, {}).get("runs", [])])
    seen: dict = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="lower center", ncol=min(4, len(seen)), fontsize=8.5, frameon=False)
    fig.suptitle("qfleet on MinAtar, on 2 CPU cores, against the MinAtar paper's DQN", fontsize=13)
    fig.tight_layout(rect=(0, 0.1 + 0.04 * (len(seen) > 4), 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare(results: dict, args) -> None:
    """The config with and without the variant's overrides, seed by seed, one run after the other."""
    for game in args.game:
        seeds = args.seeds or [0]
        rows = {"without": [], "with": []}
        with tempfile.TemporaryDirectory(prefix=f"qfleet-{game}-") as tmp:
            for seed in seeds:
                for side, overrides in (("without", ()), ("with", tuple(args.overrides))):
                    print(f"== {game} seed {seed}, {side} {args.variant}: {args.minutes:g} minutes", flush=True)
                    run = train(game, seed, args.minutes, Path(tmp), (), overrides, label=f"-{side}")
                    rows[side].append({k: run[k] for k in ("seed", "minutes", "scores", "frames", "updates", "wall_s")})
                    print(f"  {json.dumps(run['scores'])}", flush=True)
        results.setdefault("variants", {}).setdefault(game, {})[args.variant] = {
            "overrides": args.overrides,
            "minutes": args.minutes,
            **rows,
            "machine": machine(),
        }
        RESULT_FILE.write_text(json.dumps(results, indent=1) + "\n")


def load_results() -> dict:
    if RESULT_FILE.exists():
        return json.loads(RESULT_FILE.read_text())
    return {"games": {}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--game", nargs="+", choices=list(GAMES), default=list(GAMES))
    parser.add_argument("--minutes", type=float, default=20.0, help="wall clock of each run (default 20)")
    parser.add_argument(
        "--marks",
        type=float,
        nargs="*",
        default=list(MARKS_MIN),
        help="minutes at which to score the policy too, those before --minutes (default 5 10 20 40)",
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="default: 0 1 2 for breakout, 0 for the others"
    )
    parser.add_argument("--figure-only", action="store_true", help="draw docs/minatar.png from the saved results")
    parser.add_argument("--variant", help="a component's bench row: the config with --set overrides against it without")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    if bool(args.variant) != bool(args.overrides):
        parser.error("--variant NAME and --set KEY=VALUE go together")
    results = load_results()
    if args.variant:
        compare(results, args)
    elif not args.figure_only:
        for game in args.game:
            seeds = args.seeds or ([0, 1, 2] if game == "breakout" else [0])
            runs = []
            with tempfile.TemporaryDirectory(prefix=f"qfleet-{game}-") as tmp:
                for seed in seeds:
                    print(f"== {game} seed {seed}: {args.minutes:g} minutes", flush=True)
                    runs.append(train(game, seed, args.minutes, Path(tmp), tuple(args.marks)))
                    print(f"  {json.dumps(runs[-1]['scores'])}", flush=True)
            # Runs of other seeds recorded earlier stay (a game's seeds can be run one at a time), those of the
            # same config; one of an earlier config is kept aside under "superseded", out of the averages.
            tier = results.setdefault(tier_key(args.minutes), {})
            before = tier.get(game, {})
            earlier = [r for r in before.get("runs", []) if r["seed"] not in seeds]
            shipped = runs[-1]["config_hash"]
            same = [r for r in earlier if r.get("config_hash") == shipped]
            superseded = before.get("superseded", []) + [r for r in earlier if r.get("config_hash") != shipped]
            tier[game] = aggregate(game, sorted(same + runs, key=lambda r: r["seed"]))
            if superseded:
                tier[game]["superseded"] = superseded
            results["machine"] = machine()
            RESULT_FILE.write_text(json.dumps(results, indent=1) + "\n")
    figure(results)
    print(f"results: {RESULT_FILE}; figure: {FIGURE}")


if __name__ == "__main__":
    main()
