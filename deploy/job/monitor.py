"""The driver's view of a run: progress, metrics, stop conditions, summary. More: docs/modules.md."""

from __future__ import annotations

import json
import os
import posixpath
import shutil
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from actors.evaluator import rank, reaches_target
from common import storage
from common.config import Config
from common.files import write_atomic
from common.metrics import MetricsLogger
from deploy.rundir import best_policy
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import (
    CONFIG_FILE,
    METRICS_FILE,
    SNAPSHOT_GLOB,
    SUMMARY_FILE,
    TENSORBOARD_DIR,
    RunDirError,
    snapshot_name,
)
from deploy.rundir.run_dir import RunDir
from deploy.tracking import open_tracker
from deploy.tracking.sweeps import NAME_ENV

RSS_PERIOD_S = 2.0
# A stop_reason in words, for the final line.
STOPPED_BY = {
    "solved": "solved",
    "interrupted": "until interrupted",
    "max_env_steps": "to its step budget (run.max_env_steps)",
    "max_wall_s": "to its time budget (run.max_wall_s)",
    None: "stopped",
}
# Files a run's tracker is handed at its end beyond the run's own (best policy, config, summary), made
# from the run directory by the layers above the job (the CLI draws plot.png: deploy/tools may not be imported here).
END_OF_RUN_FILES: list[Callable[[Path], Path | None]] = []
# Whose memory peak_rss_mb / peak_pss_mb count, as summary.json's memory_counted says it.
DRIVER_TREE_NOTE = "this driver's process tree: with an embedded Ray, Ray's processes and every qfleet actor too"


def replay_bytes_per_transition(shards: list[dict]) -> float | None:
    """What the shards hold in memory per transition (summary.json's figure), from their stats."""
    size = sum(s.get("size", 0) for s in shards)
    return sum(s.get("bytes", 0) for s in shards) / size if size else None


def process_tree_memory_mb(pid: int | None = None) -> tuple[float, float]:
    """(RSS summed, PSS summed) of a process (default: this one) and all its
    descendants, Ray's included, in MB. Summed RSS counts a shared library
    once per process that maps it, and how much of a library is resident
    depends on the page cache; PSS splits each shared page among its sharers,
    so it sums to what the tree really holds."""
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.Error:
        return 0.0, 0.0
    rss = pss = 0
    for p in procs:
        try:
            info = p.memory_full_info()
        except psutil.Error:
            continue  # exited while we looked
        rss += info.rss
        pss += info.pss
    return rss / 2**20, pss / 2**20


@dataclass
class Counters:
    env_steps: int = 0
    updates: int = 0
    replay_size: int = 0
    policy_lag: float | None = None
    scalars: dict = field(default_factory=dict)
    stalled: list[str] = field(default_factory=list)  # "shard 1 31s": components silent past run.stall_s

    @classmethod
    def of(cls, collectors: list[dict], shards: list[dict], learner: dict, restarts: dict[str, int]) -> Counters:
        """The job's counters from its components' stats() (Collector's, a replay shard's, the Learner's),
        however hosted; `restarts`: actors/restarts, replay/restarts (and learner/restarts for a learner actor)."""
        # A restarting collector reports version -1 until its first weights.
        versions = [c["policy_version"] for c in collectors if c["policy_version"] >= 0]
        counters = cls(
            env_steps=sum(c["env_steps"] for c in collectors),
            updates=learner["updates"],
            replay_size=sum(s["size"] for s in shards),
            # A restored learner (restarted in place) is briefly behind the version collectors act with.
            policy_lag=max(0, learner["updates"] - min(versions, default=0)),
            scalars={
                **{k: v for k, v in learner.items() if k.startswith(("losses/", "timers/", "replay/"))},
                "actors/episodes": sum(c["episodes"] for c in collectors),
                "actors/env_failures": sum(c.get("env_failures", 0) for c in collectors),
                "actors/refused_weights": sum(c.get("refused_weights", 0) for c in collectors),
                **restarts,
                "replay/refused_inserts": sum(s["refused_inserts"] for s in shards),
                "replay/refused_samples": sum(s["refused_samples"] for s in shards),
            },
        )
        returns = [c["mean_return"] for c in collectors if c["mean_return"] is not None]
        if returns:
            counters.scalars["charts/episodic_return"] = sum(returns) / len(returns)
        return counters


# Stalled components the progress line names; past that it counts the rest
# (64 collectors starting on 2 cores can all be silent at once).
STALLED_NAMED = 3


def stalled_field(stalled: list[str]) -> str:
    """`STALLED shard 1 4s, collector 7 5s +12 more`: the first few by name, then a count."""
    named = ", ".join(stalled[:STALLED_NAMED])
    more = len(stalled) - STALLED_NAMED
    return f"STALLED {named}" + (f" +{more} more" if more > 0 else "")


def run_identity(resumed: RunState | None) -> tuple[str, float]:
    """(run_id, seconds its earlier sessions spent): a resumed run's own, else a new id and 0."""
    if resumed is None:
        return uuid.uuid4().hex, 0.0
    return resumed.run_id or uuid.uuid4().hex, resumed.elapsed_s


class Every:
    """A cadence (checkpoints, replay snapshots): due() once period_s passed
    since the last done() (a slow write does not make the next one due at once)."""

    def __init__(self, period_s: float):
        self.period_s, self._last = period_s, time.monotonic()

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.period_s

    def done(self) -> None:
        self._last = time.monotonic()


class RunMonitor:
    """earlier_s: seconds a resumed run already spent in its earlier sessions;
    the wall budget (run.max_wall_s) counts them too."""

    def __init__(
        self,
        config: Config,
        run_dir: RunDir | Path,
        start_time: float,
        stream=None,
        earlier_s: float = 0.0,
    ):
        self.config, self.run = config, config.run
        self.run_dir = RunDir.of(run_dir)
        self.out_dir = self.run_dir.path
        # The run's own location: its local path, or the object store URI that path is a local copy of
        # (deploy/rundir/storage.py), where the shards write their snapshots.
        self.storage_root = self.run_dir.root
        self.start_time = start_time  # the command's start: Ray start-up counts
        self.earlier_s = earlier_s
        # Looked up now, not when this module was imported: the CLI wraps sys.stderr (common/terminal.py).
        self.stream = stream if stream is not None else sys.stderr
        self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.metrics, first_row = self._open_metrics(start_time)
        # Beside metrics.jsonl, on a thread of its own (deploy/tracking): never in the run's way.
        self.tracker = open_tracker(
            self.run.tracking,
            self.run.tracking_experiment,
            self.out_dir,
            self.stream,
            config.to_dict(),
            # A sweep's trial is named by its trial (its run directory is TRIAL/run).
            name=os.environ.get(NAME_ENV) or posixpath.basename(self.storage_root.rstrip("/")) or self.out_dir.name,
            tags={"qfleet.run_dir": self.storage_root, "qfleet.env_id": config.env.id},
        )
        if self.tracker is not None:
            self.tracker.log(first_row)
        self.counters = Counters()
        self.last_eval: dict | None = None
        self.best_eval: float | None = None
        self.solved_at: dict | None = None  # counters and time when first solved
        self.confirmations: list[dict] = []  # every confirming evaluation, passed or not
        # The run's best policy so far (a resumed run's is on disk already; one written before records
        # carried their epsilon was measured at this run's run.eval_epsilon, as evaluations are now).
        self.best_policy: dict | None = best_policy.read_record(self.out_dir)
        if self.best_policy is not None and self.best_policy.get("epsilon") is None:
            self.best_policy["epsilon"] = self.run.eval_epsilon
        self.extra: dict = {}  # more summary fields (e.g. q_error for exact models)
        self._last_print = 0.0
        self._rate_mark: tuple[float, int, int] | None = None  # set by the first tick (a resumed run starts high)
        self._rates = (0.0, 0.0)
        self._refused_mark, self._held = 0, False  # the rate limiter's refusals so far; whether it held collection
        self.stop_reason: str | None = None
        self.peak_rss_mb = 0.0
        self.peak_pss_mb = 0.0
        self._last_rss = 0.0
        self._more_memory = None  # () -> (RSS, PSS) MB of processes outside this tree
        self.memory_counted = DRIVER_TREE_NOTE
        # Called with progress() after each evaluation (a sweep's trial).
        self.on_eval_listener: Callable[[dict], None] | None = None

    def _open_metrics(self, start_time: float) -> tuple[MetricsLogger, dict]:
        """metrics.jsonl (and TensorBoard's files) with its first row, and config.json; (the logger, that row)."""
        try:
            metrics = MetricsLogger(self.out_dir / METRICS_FILE, self.out_dir / TENSORBOARD_DIR)
        except OSError as e:
            raise RunDirError(f"{self.out_dir}: cannot write metrics ({e.strerror or e})") from None
        try:
            first_row = metrics.log(0, {}, at=start_time)  # the command's start: plots count wall time from it
            document = json.dumps(self.config.to_dict(), indent=2, sort_keys=True).encode()
            write_atomic(self.out_dir / CONFIG_FILE, document)
        except OSError as e:
            metrics.close()
            raise RunDirError(f"{self.out_dir}: cannot write config.json ({e.strerror or e})") from None
        return metrics, first_row

    def resumed_from(self, state: RunState) -> None:
        """A resumed run: its best evaluation so far, its first solve and
        confirmations (never rewritten by a later session), and where it took
        up (summary.json's resumed_at)."""
        self.best_eval = state.best_eval_return
        if state.history is not None:
            self.solved_at = state.history["solved_at"]
            self.confirmations = list(state.history["confirmations"])
        self.extra["resumed_at"] = {
            "updates": state.updates,
            "env_steps": sum(c["env_steps"] for c in state.collectors),
            "elapsed_s": state.elapsed_s,
        }

    def history(self) -> dict:
        """What a checkpoint keeps of the run's evaluations for a resume (RunState.history)."""
        return {"solved_at": self.solved_at, "confirmations": self.confirmations}

    def count_memory_of(self, probe, note: str) -> None:
        """Add `probe()`'s (RSS, PSS) in MB to every memory sample (on a
        cluster, the actors' own processes), and say so in summary.json."""
        self._more_memory, self.memory_counted = probe, note

    def elapsed(self, at: float | None = None) -> float:
        """Seconds since this command started."""
        return (at if at is not None else time.time()) - self.start_time

    def total_elapsed(self) -> float:
        """Seconds of this run in all its sessions (what run.max_wall_s limits)."""
        return self.earlier_s + self.elapsed()

    def on_eval(self, result: dict) -> None:
        """Record an evaluation (actors/evaluator.py), its returns at the
        run's run.eval_epsilon: the first whose confirmation reaches the target
        solves the run; one that beats the best policy so far (and carries its
        weights) replaces it on disk. A confirmation's greedy mean is logged
        and kept beside, never judged by."""
        self.last_eval = result
        ret = result["mean_return"]
        self.best_eval = ret if self.best_eval is None else max(self.best_eval, ret)
        self._log({"charts/eval_return": ret, "charts/eval_min_return": result.get("min_return")})
        if "q_error" in result:
            # An env with an exact model: solved means Q is close to Q* and the
            # greedy policy is optimal, not a return (which is noisy here).
            self.extra["q_error"] = result["q_error"]
            self.extra["policy_matches_optimal"] = result["policy_matches_optimal"]
            self._log({"charts/q_error": result["q_error"]})
        solved = (
            result["solved"]
            if "solved" in result
            else reaches_target(result, self.run.target_return, self.run.target_q_error)
        )
        confirmation = result.get("confirmation")
        if confirmation is not None:
            greedy = confirmation.get("greedy_mean_return")
            self.confirmations.append(
                {
                    "policy_version": result["policy_version"],
                    "epsilon": confirmation.get("epsilon", self.run.eval_epsilon),
                    "screening_return": ret,
                    "confirm_return": confirmation["mean_return"],
                    "confirm_greedy_return": greedy,
                    "solved": bool(solved),
                }
            )
            self._log({"charts/confirm_return": confirmation["mean_return"], "charts/eval_greedy_return": greedy})
        if self.solved_at is None and solved:
            self.solved_at = {
                # Until the confirmation ends (it runs beside training); with no
                # confirmation, when the solving version's evaluation began, as
                # the SB3 peer of tests/bench counts it.
                # From the run's start: a resumed run's earlier sessions count.
                "time_s": self.earlier_s
                + self.elapsed(result["time"] if confirmation is not None else result["started"]),
                "env_steps": self.counters.env_steps,
                "updates": self.counters.updates,
                "eval_return": confirmation["mean_return"] if confirmation is not None else ret,
                # The greedy mean beside it: the confirmation's greedy episodes, else (no confirmation) the
                # screening's own where it played greedily, else unknown.
                "greedy_return": (confirmation or result).get("greedy_mean_return"),
                "epsilon": result.get("epsilon", self.run.eval_epsilon),
                "screening": best_policy.eval_record(result),
                "confirmation": best_policy.eval_record(confirmation),
            }
        self._keep_if_best(result)
        if self.on_eval_listener is not None:
            self.on_eval_listener(self.progress())

    def progress(self) -> dict:
        """Where the run stands, in numbers (what a sweep's trial reports to Ray Tune)."""
        last = self.last_eval or {}
        out = {
            "eval_return": last.get("mean_return"),
            "best_eval_return": self.best_eval,
            "env_steps": self.counters.env_steps,
            "updates": self.counters.updates,
            "run_s": self.total_elapsed(),
            "solved": self.solved_at is not None,
            "time_to_solve_s": self.solved_at["time_s"] if self.solved_at is not None else None,
        }
        if "q_error" in self.extra:
            out["q_error"] = self.extra["q_error"]
        return out

    def _keep_if_best(self, result: dict) -> None:
        weights = result.get("weights")
        if weights is None:
            return
        kept = self.best_policy
        # A record measured at another epsilon (a config.json edited between sessions) ranks by another
        # measure: the first result of this one replaces it.
        if (
            kept is not None
            and kept["epsilon"] == self.run.eval_epsilon
            and rank(result) <= best_policy.rank_of_record(kept)
        ):
            return
        record = best_policy.record_of(result, self.run.eval_epsilon)
        try:
            best_policy.write(self.out_dir, weights, record)
        except OSError as e:
            raise RunDirError(f"{self.out_dir}: cannot write {best_policy.FILE} ({e.strerror or e})") from None
        self.best_policy = record

    def _solve_summary(self) -> dict:
        """summary.json's solve: both evaluations, and the confirmed mean at the run's epsilon with the greedy
        one beside (a solve a resumed run recorded before they were kept has neither: its epsilon is the run's)."""
        at = self.solved_at or {}
        return {
            "epsilon": at.get("epsilon", self.run.eval_epsilon),
            "eval_return": at.get("eval_return"),
            "greedy_return": at.get("greedy_return"),
            **{k: at.get(k) for k in ("screening", "confirmation")},
        }

    def tick(self, counters: Counters) -> None:
        self.counters = counters
        now = time.time()
        if self._rate_mark is None:
            self._rate_mark = (now, counters.env_steps, counters.updates)
        t0, s0, u0 = self._rate_mark
        if now - t0 >= 1.0:
            self._rates = ((counters.env_steps - s0) / (now - t0), (counters.updates - u0) / (now - t0))
            self._rate_mark = (now, counters.env_steps, counters.updates)
            # Inserts the rate limiter refused meanwhile: collection is held for the learner (samples_per_insert).
            refused = int(counters.scalars.get("replay/refused_inserts", 0) or 0)
            self._held = refused > self._refused_mark
            self._refused_mark = refused
        if now - self._last_rss >= RSS_PERIOD_S:
            self._last_rss = now
            rss, pss = process_tree_memory_mb()
            if self._more_memory is not None:
                more = self._more_memory()
                rss, pss = rss + more[0], pss + more[1]
            self.peak_rss_mb, self.peak_pss_mb = max(self.peak_rss_mb, rss), max(self.peak_pss_mb, pss)
        if now - self._last_print >= self.run.progress_period_s:
            self._last_print = now
            self._print(self.progress_line())
            self._log(
                {
                    "charts/env_steps_per_s": self._rates[0],
                    "charts/updates_per_s": self._rates[1],
                    "charts/learner_updates": counters.updates,
                    "replay/size": counters.replay_size,
                    "actors/policy_lag": counters.policy_lag,
                    **counters.scalars,
                },
            )

    def progress_line(self, width: int | None = None) -> str:
        """The progress line; given a terminal's width, fitted to it: the
        padding goes first, then the fields from the right (lag, replay, ...),
        so a live line never wraps (a wrapped one leaves half-lines behind)."""
        c = self.counters
        ev = f"{self.last_eval['mean_return']:.1f}" if self.last_eval else "-"
        lag = f"{c.policy_lag:.0f}" if c.policy_lag is not None else "-"
        fields = [
            (f"[{self.elapsed():6.1f}s]", f"[{self.elapsed():.1f}s]"),
            (f"steps {c.env_steps:>9,}", f"steps {c.env_steps:,}"),
            (f"eval {ev:>7}", f"eval {ev}"),
            (f"upd/s {self._rates[1]:6.0f}", f"upd/s {self._rates[1]:.0f}"),
            (f"steps/s {self._rates[0]:7.0f}", f"steps/s {self._rates[0]:.0f}"),
            (f"replay {c.replay_size:>8,}", f"replay {c.replay_size:,}"),
            (f"lag {lag:>5}", f"lag {lag}"),
        ]
        # A solve criterion of the run's own (an exact model's q_error) beside eval, which it stands for:
        # a narrow terminal drops fields from the right, and the criterion must outlast lag and replay.
        fields[3:3] = [(f"{k} {v:.3f}",) * 2 for k, v in self.extra.items() if isinstance(v, float)]
        if self._held and self._rates[0] < 1.0:  # why steps/s reads 0: the learner is behind, not the envs
            fields.insert(3, ("collection held by replay.samples_per_insert", "held by samples_per_insert"))
        if c.stalled:  # kept near the front: a narrow terminal drops fields from the right
            fields.insert(2, (stalled_field(c.stalled),) * 2)
        restarts = (c.scalars.get("actors/restarts", 0), c.scalars.get("replay/restarts", 0))
        if any(restarts):
            fields.append((f"restarts {restarts[0]} collector / {restarts[1]} shard",) * 2)
        env_failures = int(c.scalars.get("actors/env_failures", 0) or 0)
        if env_failures:  # the tracebacks are in the collectors' logs, off the terminal
            fields.append((f"env failures {env_failures}",) * 2)
        line = fields[0][0] + " " + "  ".join(padded for padded, _ in fields[1:])
        if width is None or len(line) <= width:
            return line
        compact = [short for _, short in fields]
        while len(compact) > 1 and len(" ".join(compact)) > width:
            compact.pop()
        return " ".join(compact)[:width]

    def _print(self, line: str) -> None:
        if self.live:
            # The last column stays free: a line that fills it wraps on some terminals.
            width = shutil.get_terminal_size().columns - 1
            self.stream.write("\r\x1b[2K" + (line if len(line) <= width else self.progress_line(width)))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def _log(self, scalars: dict) -> None:
        try:
            row = self.metrics.log(self.counters.env_steps, scalars)
        except OSError as e:
            raise RunDirError(f"{self.out_dir}: cannot write metrics.jsonl ({e.strerror or e})") from None
        if self.tracker is not None:
            self.tracker.log(row)

    def _track_end(self, summary: dict) -> None:
        """The tracker's end: the summary and the run's files, within its wait (deploy/tracking)."""
        if self.tracker is None:
            return
        files = [self.out_dir / name for name in (best_policy.FILE, CONFIG_FILE, SUMMARY_FILE)]
        for make in END_OF_RUN_FILES:
            try:
                made = make(self.out_dir)
            except Exception as e:  # noqa: BLE001 - a file for the tracker (a plot) is not worth the run's end
                self.stream.write(f"qfleet: warning: tracking: {type(e).__name__}: {str(e)[:200]}\n")
                made = None
            if made is not None:
                files.append(made)
        self.tracker.finish(summary, files)

    def should_stop(self, interrupted: bool = False) -> str | None:
        if interrupted:
            self.stop_reason = "interrupted"
        elif self.solved_at is not None and self.run.stop_on_target:
            self.stop_reason = "solved"
        elif self.counters.env_steps >= self.run.max_env_steps:
            self.stop_reason = "max_env_steps"
        elif self.total_elapsed() >= self.run.max_wall_s:
            self.stop_reason = "max_wall_s"
        return self.stop_reason

    def summary(self) -> dict:
        wall = self.elapsed()
        c = self.counters
        solved = self.solved_at is not None
        at = self.solved_at or {}  # read only when solved
        final_eval = at["eval_return"] if solved else (self.last_eval or {}).get("mean_return")
        final_greedy = at.get("greedy_return") if solved else (self.last_eval or {}).get("greedy_mean_return")
        return {
            "env_id": self.config.env.id,
            "status": "interrupted" if self.stop_reason == "interrupted" else "finished",
            "solved": solved,
            "time_to_solve_s": at["time_s"] if solved else None,
            # At the run's measure (run.eval_epsilon), as every return here is; the greedy one beside where known.
            "eval_epsilon": self.run.eval_epsilon,
            "final_eval_return": final_eval,
            "final_greedy_return": final_greedy,
            "env_steps": at["env_steps"] if solved else c.env_steps,
            "learner_updates": at["updates"] if solved else c.updates,
            "wall_s": wall,
            "total_wall_s": self.earlier_s + wall,
            # Over all of the run's sessions, as the counters are.
            "env_steps_per_s": c.env_steps / (self.earlier_s + wall) if wall > 0 else 0.0,
            "updates_per_s": c.updates / (self.earlier_s + wall) if wall > 0 else 0.0,
            "stop_reason": self.stop_reason,
            "best_eval_return": self.best_eval,
            "solve": self._solve_summary() if solved else None,
            "confirmations": self.confirmations,
            "best_policy": (
                {**self.best_policy, **best_policy.scores(self.best_policy), "file": best_policy.FILE}
                if self.best_policy
                else None
            ),
            "peak_rss_mb": self.peak_rss_mb,
            "peak_pss_mb": self.peak_pss_mb,
            "memory_counted": self.memory_counted,
            **self.extra,
            "config": self.config.to_dict(),
        }

    def finish(self) -> dict:
        if self.live:
            self.stream.write("\n")
        summary = self.summary()
        self._write_summary(summary)
        self.metrics.close()
        self._track_end(summary)
        if summary["status"] == "finished" and not self.run.keep_replay_snapshots:
            # Over for good (qfleet resume refuses it): the snapshots, as large as the replay, serve nothing.
            for snapshot in self.out_dir.glob(SNAPSHOT_GLOB):
                try:
                    snapshot.unlink(missing_ok=True)
                except OSError as e:  # not a file (something else took the name): it costs space only
                    self.stream.write(f"qfleet: warning: could not remove {snapshot} ({e.strerror or e})\n")
            if storage.is_uri(self.storage_root):
                try:
                    for j in range(self.config.replay.num_shards):
                        storage.remove(storage.join(self.storage_root, snapshot_name(j)))
                except Exception as e:  # noqa: BLE001 - the run is over and recorded; what is left costs space only
                    self.stream.write(
                        f"qfleet: warning: could not remove the replay snapshots from {self.storage_root} ({type(e).__name__}: {e})\n"
                    )
        self.stream.write(self.final_line(summary) + "\n")
        return summary

    def final_line(self, s: dict) -> str:
        """The run's last line: its verdict (with the counts at the solve, which summary.json keeps), its
        measure, then the counts it ended at (those of the progress line above it) and where its summary is."""
        c = self.counters
        final, greedy, epsilon = s["final_eval_return"], s["final_greedy_return"], s["eval_epsilon"]
        measure = f"eval {'-' if final is None else f'{final:.2f}'}" + (
            f" at epsilon {epsilon:g}" + (f" (greedy {greedy:.2f})" if greedy is not None else "") if epsilon else ""
        )
        ended = f"{c.env_steps:,} env steps, {c.updates:,} updates"
        if s["solved"]:
            verdict = (
                f"solved in {s['time_to_solve_s']:.1f}s at {s['env_steps']:,} env steps, "
                f"{s['learner_updates']:,} updates; {measure}"
            )
            how = (
                "ended"
                if s["stop_reason"] == "solved"
                else f"trained on {STOPPED_BY.get(s['stop_reason'], s['stop_reason'])}"
            )
            verdict += f"; {how} at {ended}"
        else:
            verdict = f"not solved, trained {STOPPED_BY.get(s['stop_reason'], s['stop_reason'])}; {measure}; {ended}"
        return f"{s['env_id']}: {verdict}; summary: {storage.join(self.storage_root, 'summary.json')}"

    def fail(self, error: str) -> dict:
        """A run that failed: summary.json says so (status "failed", the error's
        line), so a crash is never read as an unsolved run. Best effort: the
        failure may be that the run directory cannot be written."""
        if self.live:
            self.stream.write("\n")
        summary = {**self.summary(), "status": "failed", "error": error}
        try:
            self._write_summary(summary)
        except RunDirError:
            pass
        try:
            self.metrics.close()
        except OSError:
            pass
        self._track_end(summary)
        return summary

    def _write_summary(self, summary: dict) -> None:
        try:
            write_atomic(self.out_dir / SUMMARY_FILE, (json.dumps(summary, indent=2) + "\n").encode())
        except OSError as e:
            raise RunDirError(f"{self.out_dir}: cannot write summary.json ({e.strerror or e})") from None
