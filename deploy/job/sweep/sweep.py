"""A sweep on Ray Tune: each trial is a whole qfleet job, its resources one placement group. More: docs/modules.md."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from common.config import Config, apply_overrides, from_dict
from common.errors import RefusedInput
from common.files import UnsafeFile, read_text_bounded, refuse_unless_regular, write_atomic
from deploy.job.sweep.space import Param, SweepSpaceError, from_record, overrides_of, to_tune
from deploy.rundir.layout import RunDirError
from deploy.rundir.sweep_dir import (
    BEST_FILE,
    MAX_SPEC_BYTES,
    RUN_SUBDIR,
    STARTED_FILE,
    SWEEP_FILE,
    TRIALS_FILE,
    shown,
    trial_dir_name,
)
from deploy.tracking.sweeps import NAME_ENV, open_sweep

# metric -> (what Tune compares, its mode)
# time_to_solve: time_to_solve_s where solved, else UNSOLVED_BUDGETS budgets.
METRICS = {"eval_return": ("eval_return", "max"), "time_to_solve": ("time_to_solve", "min")}
SCHEDULERS = ("asha", "none")
SEARCHES = ("random", "optuna")
# Unsolved, a trial's time_to_solve counts as this many budgets (a number: Optuna and ASHA need one).
UNSOLVED_BUDGETS = 2.0
# A trial's error.txt (Tune's: the traceback) is read whole up to this size.
MAX_ERROR_BYTES = 4 << 20
# Tune writes its experiment state at most this often: a killed driver loses at most this much of it.
STATE_PERIOD_S = 2


@dataclass
class SweepSpec:
    config_path: str  # the base config file (shown in best.toml's header)
    base: dict  # its parsed document, the command's --set applied
    space: list[Param]
    trials: int
    scheduler: str = "asha"
    search: str = "random"
    metric: str = "eval_return"
    budget_s: float = 60.0
    concurrent: int | None = None  # None: as many as the cluster holds
    seed: int | None = None  # the search's own seed

    def to_json(self) -> dict:
        return {
            "config_path": self.config_path,
            "base": self.base,
            "space": [p.to_dict() for p in self.space],
            "trials": self.trials,
            "scheduler": self.scheduler,
            "search": self.search,
            "metric": self.metric,
            "budget_s": self.budget_s,
            "concurrent": self.concurrent,
            "seed": self.seed,
        }

    @classmethod
    def from_json(cls, data: dict) -> SweepSpec:
        """The spec from to_json()'s document (KeyError, TypeError, ValueError if malformed)."""
        return cls(
            config_path=str(data["config_path"]),
            base=dict(data["base"]),
            space=from_record(data["space"]),
            trials=int(data["trials"]),
            scheduler=str(data["scheduler"]),
            search=str(data["search"]),
            metric=str(data["metric"]),
            budget_s=float(data["budget_s"]),
            concurrent=None if data.get("concurrent") is None else int(data["concurrent"]),
            seed=None if data.get("seed") is None else int(data["seed"]),
        )

    def check(self) -> None:
        """Everything a sweep is refused for before Ray starts (SweepSpaceError: one line)."""
        if self.trials < 1:
            raise SweepSpaceError(f"--trials: must be at least 1, got {self.trials}")
        if self.concurrent is not None and self.concurrent < 1:
            raise SweepSpaceError(f"--concurrent: must be at least 1, got {self.concurrent}")
        if not (self.budget_s > 0 and math.isfinite(self.budget_s)):
            raise SweepSpaceError(f"--budget-s: must be a positive number of seconds, got {self.budget_s:g}")
        if self.scheduler not in SCHEDULERS:
            raise SweepSpaceError(f"--scheduler: one of {', '.join(SCHEDULERS)}, got {self.scheduler!r}")
        if self.search not in SEARCHES:
            raise SweepSpaceError(f"--search: one of {', '.join(SEARCHES)}, got {self.search!r}")
        if self.metric not in METRICS:
            raise SweepSpaceError(f"--metric: one of {', '.join(METRICS)}, got {self.metric!r}")
        trial_config(self, {})  # the base config with the sweep's own settings


def read_spec(out_dir: Path) -> SweepSpec:
    """The spec a sweep was started with (OUT/sweep.json), checked again.

    SweepSpaceError (one line) for a directory that is not a sweep's, a sweep.json
    that cannot be read, and one edited since the sweep started (the changes
    named): Tune resumes the space, trials and scheduler it saved then, so
    an edited sweep.json would run the old sweep under a new description."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        why = "not a directory" if out_dir.exists() else "no such directory"
        raise SweepSpaceError(f"{out_dir}: {why}, so not a qfleet sweep directory")
    path = out_dir / SWEEP_FILE
    try:
        data = _read_json(path)
    except FileNotFoundError:
        raise SweepSpaceError(f"{out_dir}: not a qfleet sweep directory (no {SWEEP_FILE})") from None
    try:
        started = _read_json(out_dir / STARTED_FILE)
    except FileNotFoundError:
        started = data  # a sweep started before the copy was kept: nothing to compare
    if started != data:
        changes = spec_changes(started, data)
        shown_changes = "; ".join(changes[:3]) + ("; ..." if len(changes) > 3 else "")
        raise SweepSpaceError(
            f"{path}: edited since the sweep started ({shown_changes}); a resume runs the sweep Tune saved, "
            f"so it is refused: put sweep.json back (as started: {out_dir / STARTED_FILE}) "
            "or start a new sweep with --out"
        )
    try:
        spec = SweepSpec.from_json(data)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise SweepSpaceError(f"{path}: malformed ({type(e).__name__}: {e})") from None
    spec.check()
    return spec


def _read_json(path: Path):
    """A sweep file's JSON; SweepSpaceError naming it for anything but FileNotFoundError (which passes)."""
    try:
        return json.loads(read_text_bounded(path, MAX_SPEC_BYTES, "a sweep's spec"))
    except FileNotFoundError:
        raise
    except IsADirectoryError:
        raise SweepSpaceError(f"{path}: a directory, not a sweep's spec") from None
    except UnsafeFile as e:  # a FIFO, a device, too large: refused without waiting on it
        raise SweepSpaceError(f"{path}: {e}") from None
    except OSError as e:
        raise SweepSpaceError(f"{path}: unreadable ({e.strerror or e})") from None
    except (ValueError, RecursionError) as e:  # not UTF-8, not JSON, nested absurdly deep
        raise SweepSpaceError(f"{path}: not valid JSON ({type(e).__name__}: {str(e)[:80]})") from None


_ABSENT = object()


def spec_changes(before: dict, after: dict) -> list[str]:
    """What differs between two sweep.json documents, a phrase per change:
    the space by parameter, the base config by dotted key, the rest by field."""
    if not (isinstance(before, dict) and isinstance(after, dict)):
        return ["its whole document"]
    changes: list[str] = []
    for name in sorted(set(before) | set(after)):
        a, b = before.get(name, _ABSENT), after.get(name, _ABSENT)
        if a == b:
            continue
        if name == "space" and isinstance(a, list) and isinstance(b, list):
            changes += _space_changes(a, b)
        elif name == "base" and isinstance(a, dict) and isinstance(b, dict):
            flat_a, flat_b = _flat(a), _flat(b)
            changes += [
                f"base {key}: {_brief(flat_a.get(key, _ABSENT))} -> {_brief(flat_b.get(key, _ABSENT))}"
                for key in sorted(set(flat_a) | set(flat_b))
                if flat_a.get(key, _ABSENT) != flat_b.get(key, _ABSENT)
            ]
        else:
            changes.append(f"{name}: {_brief(a)} -> {_brief(b)}")
    return changes or ["its layout"]


def _space_changes(before: list, after: list) -> list[str]:
    def by_key(records: list) -> dict:
        return {str(r.get("key")): r for r in records if isinstance(r, dict)}

    a, b = by_key(before), by_key(after)
    changes = []
    for key in sorted(set(a) | set(b)):
        if key not in b:
            changes.append(f"space: {key} removed")
        elif key not in a:
            changes.append(f"space: {key} added ({_distribution(b[key])})")
        elif a[key] != b[key]:
            changes.append(f"space: {key} {_distribution(a[key])} -> {_distribution(b[key])}")
    return changes or ["space: its order"]


def _distribution(record: dict) -> str:
    return f"{record.get('kind')} {_brief(record.get('values'))}"


def _flat(table: dict, prefix: str = "") -> dict:
    flat: dict = {}
    for key, value in table.items():
        if isinstance(value, dict) and value:
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _brief(value) -> str:
    if value is _ABSENT:
        return "(absent)"
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def refuse_unsafe_outputs(out_dir: Path) -> None:
    """RunDirError (one line) where a file the sweep writes at its end is a
    FIFO, a device, a directory or a link: refused before anything runs, not
    after the trials (the write would refuse it then)."""
    for name in (TRIALS_FILE, BEST_FILE):
        try:
            refuse_unless_regular(Path(out_dir) / name, f"the sweep's {name}")
        except UnsafeFile as e:
            raise RunDirError(str(e)) from None


def trial_config(spec: SweepSpec, params: dict, scale: float | None = None) -> Config:
    """A trial's config: the base, its sampled values, the budget, packed into its
    placement group; given the bundles' `scale`, its actors' share fitted into them."""
    sweep_own = [f"run.max_wall_s={float(spec.budget_s)!r}", 'placement.mode="pack"']
    config = from_dict(apply_overrides(spec.base, overrides_of(params) + sweep_own))
    if scale is None:
        return config
    packed = config.placement.pack_cpus * scale * PACK_MARGIN
    return from_dict(apply_overrides(spec.base, overrides_of(params) + sweep_own + [f"placement.pack_cpus={packed!r}"]))


def trial_bundles(config: Config, scale: float = 1.0) -> list[dict]:
    """A trial's placement group: the learner (in the trial's own process), then
    every collector, shard and the evaluator packed together."""
    p, l = config.placement, config.learner
    head = {"CPU": p.learner_num_cpus * scale}
    gpus = max(l.num_gpus, 1.0 if l.device == "cuda" else 0.0)
    if gpus:
        head["GPU"] = gpus
    packed = {"CPU": (p.pack_cpus + p.evaluator_num_cpus) * scale}
    return [head, packed]


# The packed actors ask a little less than their bundle holds: Ray rounds each
# fractional share to 1e-4 CPU, and six shares of 1/6 would round to 1.0002.
PACK_MARGIN = 0.99


def metric_value(spec: SweepSpec, progress: dict) -> float | None:
    if spec.metric == "time_to_solve":
        solved = progress.get("time_to_solve_s")
        return float(solved) if solved is not None else UNSOLVED_BUDGETS * spec.budget_s
    return progress.get("eval_return")


def run_trial(params: dict, spec_json: dict, scale: float, out_dir: str, tracking_env: dict | None = None) -> None:
    """Tune's trainable: one qfleet job with `params` applied, reported as it evaluates.
    tracking_env: what the trial's tracker needs to file it with its sweep (deploy/tracking/sweeps.py)."""
    from ray import tune

    from deploy.job.process.signals import StopRequest
    from deploy.job.ray.launch import run_ray
    from deploy.job.ray.locations import driver_whereabouts
    from deploy.rundir.layout import claim

    spec = SweepSpec.from_json(spec_json)
    config = trial_config(spec, params, scale)  # within the trial's bundles
    # In the sweep's own directory, not Tune's local staging one (which Tune
    # copies to it, racing the run's own writes): every node must see it.
    run_dir = Path(out_dir) / trial_dir_name(tune.get_context().get_trial_id()) / RUN_SUBDIR
    os.environ.update({**(tracking_env or {}), NAME_ENV: run_dir.parent.name})  # this trial's own process
    node_ip = driver_whereabouts()["node_ip"]

    def with_metric(progress: dict) -> dict:
        return {**progress, METRICS[spec.metric][0]: metric_value(spec, progress), "node_ip": node_ip}

    def report(progress: dict) -> None:
        tune.report(with_metric(progress))

    # A trial restarted from scratch (its sweep's driver was killed) moves its unfinished run aside.
    with claim(run_dir, force=True) as held:
        summary = run_ray(config, held, time.time(), learner_in_driver=True, stop=StopRequest(), on_eval=report)
    final = {
        "eval_return": summary.get("final_eval_return"),
        "best_eval_return": summary.get("best_eval_return"),
        "env_steps": summary.get("env_steps"),
        "updates": summary.get("learner_updates"),
        "run_s": summary.get("total_wall_s"),
        "solved": summary.get("solved"),
        "time_to_solve_s": summary.get("time_to_solve_s"),
        "stop_reason": summary.get("stop_reason"),
        "nodes": " ".join(sorted(_nodes_of(summary) | {node_ip})),
    }
    if "q_error" in summary:
        final["q_error"] = summary["q_error"]
    tune.report({**with_metric(final), "final": True})


def _nodes_of(summary: dict) -> set[str]:
    """The node IPs summary.json places the job's actors on."""
    found: set[str] = set()

    def walk(node) -> None:
        if isinstance(node, dict):
            ip = node.get("node_ip")
            if isinstance(ip, str):
                found.add(ip)
            for key, value in node.items():
                if key != "placement":  # the nodes the plan saw, not where actors ran
                    walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk({k: v for k, v in summary.items() if k != "config"})
    return found


def _trial_dirname(trial) -> str:  # Tune's trial_dirname_creator
    return trial_dir_name(trial.trial_id)


def _scale_for(spec: SweepSpec, config: Config, cluster_cpus: float, local: bool) -> float:
    """On one machine, --concurrent K trials that would not fit share its CPUs:
    each trial's bundles shrink to 1/K of them (logical CPUs; the cores are
    shared either way). On a cluster, trials take what they ask for."""
    need = sum(b["CPU"] for b in trial_bundles(config))
    if not local or spec.concurrent is None or spec.concurrent * need <= cluster_cpus:
        return 1.0
    return cluster_cpus / (spec.concurrent * need) * 0.98


def _scheduler(spec: SweepSpec):
    if spec.scheduler == "none":
        return None
    from ray.tune.schedulers import ASHAScheduler

    # Rungs at 1/6, 1/2 of the budget (reduction factor 3): a trial below the
    # top third of those that reached a rung stops there.
    return ASHAScheduler(
        time_attr="time_total_s",
        max_t=spec.budget_s,  # type: ignore[arg-type]  # annotated int by Ray; its rungs take seconds as floats
        grace_period=max(1.0, spec.budget_s / 6),  # type: ignore[arg-type]  # likewise
        reduction_factor=3,
    )


def _searcher(spec: SweepSpec):
    if spec.search == "random":
        return None
    from ray.tune.search.optuna import OptunaSearch

    return OptunaSearch(seed=spec.seed)


# When this command started: the narrator's times count from it. Tune pickles
# the callbacks with the sweep and a resume runs the unpickled ones, so no
# start time or stream is kept in them.
_COMMAND_START = time.time()


class _Narrator:
    """One line per trial start and end on stderr (Tune's own tables are off)."""

    def make(self):
        from ray.tune import Callback

        narrator = self

        class Lines(Callback):
            def on_trial_start(self, iteration, trials, trial, **info):
                narrator.say(f"trial {trial.trial_id} started: {_params(trial.config)}")

            def on_trial_complete(self, iteration, trials, trial, **info):
                last = trial.last_result or {}
                how = last.get("stop_reason") if last.get("final") else "stopped early by the scheduler"
                narrator.say(f"trial {trial.trial_id} ended ({how}): {_outcome(last)}")

            def on_trial_error(self, iteration, trials, trial, **info):
                narrator.say(f"trial {trial.trial_id} failed: {_error_line(trial)}")

        return Lines()

    def say(self, text: str) -> None:
        print(f"tune {time.time() - _COMMAND_START:6.0f} s  {text}", file=sys.stderr, flush=True)


def _params(config: dict) -> str:
    return ", ".join(f"{k}={shown(v)}" for k, v in sorted(config.items()))


def _outcome(last: dict) -> str:
    parts = []
    if last.get("best_eval_return") is not None:
        parts.append(f"best eval {last['best_eval_return']:.1f}")
    if last.get("time_to_solve_s") is not None:
        parts.append(f"solved at {last['time_to_solve_s']:.1f} s")
    if last.get("time_total_s") is not None:
        parts.append(f"{last['time_total_s']:.0f} s")
    return ", ".join(parts) or "no evaluation"


def _error_line(trial) -> str:
    path = getattr(trial, "error_file", None) or ""
    try:
        text = read_text_bounded(path, MAX_ERROR_BYTES, "a trial's error file") if path else ""
    except (OSError, ValueError):  # UnsafeFile among them: the line below says the process ended
        text = ""
    return _last_error_line(text) or "the trial's process ended unexpectedly"


def _last_error_line(text: str) -> str:
    """The exception line of a traceback (its last line that names an error)."""
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "Error" in ln or "Exception" in ln:
            return ln[:300]
    return lines[-1][:300] if lines else ""


def run_sweep(spec: SweepSpec, out_dir: Path, address: str | None = None, resume: bool = False) -> list[dict]:
    """Run (or resume) the sweep in out_dir; returns the trials' rows (also in trials.csv)."""
    # torch before Ray Tune's pyarrow and pandas: loaded after them, in a Ray job's
    # driver, libtorch_cpu failed ("Intel oneMKL FATAL ERROR: Cannot load libtorch_cpu.so").
    import torch  # noqa: F401
    from ray import tune

    from deploy.job.process.session import record_session
    from deploy.job.ray.ray_session import ray_session

    out_dir = Path(out_dir).resolve()
    local = not (address or os.environ.get("RAY_ADDRESS"))
    _prepare(spec, out_dir, resume, local)
    with ray_session(address):
        import ray

        if local:
            from deploy.job.ray.ray_session import private_dir

            record_session(out_dir, private_dir())
        base = trial_config(spec, {})
        scale = _scale_for(spec, base, float(ray.cluster_resources().get("CPU", 0.0)), local)
        tracking = open_sweep(base.run.tracking, base.run.tracking_experiment, out_dir, _about(spec), sys.stderr)
        narrator = _Narrator()
        tuner = _tuner(spec, out_dir, resume, base, scale, tracking.env, narrator)
        if not local:
            # A Ray job's driver runs in its working_dir package, which Ray may delete once the
            # trials that shared its runtime env are gone; Tune's last listing of the experiment
            # then failed in os.getcwd(). The sweep's own directory outlives it.
            sys.path[:] = [os.path.abspath(p) if p in ("", ".") else p for p in sys.path]
            os.chdir(out_dir)
        # A failed trial is one narrator line and a trials.csv row; Tune would also log its traceback.
        logging.getLogger("ray.tune").setLevel(logging.CRITICAL)
        try:
            tuner.fit()
        except BaseException:
            tracking.finish([], failed=True)
            raise
        # The trials as Tune saved them, not as its last loop left them: after
        # a Ctrl-C the trials it was running read TERMINATED there, RUNNING in
        # the saved state (which a resume runs again).
        rows = trial_rows(spec, tune.ExperimentAnalysis(str(out_dir)).trials, out_dir)
    _write_results(spec, rows, out_dir, tracking)
    return rows


def _prepare(spec: SweepSpec, out_dir: Path, resume: bool, local: bool) -> None:
    """Before Ray: the sweep's directory and files (a new sweep's), Tune's settings, the reaper of an embedded Ray."""
    from deploy.job.process.session import record_session, start_reaper

    out_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        document = json.dumps(spec.to_json(), indent=1).encode()
        write_atomic(out_dir / SWEEP_FILE, document)
        write_atomic(out_dir / STARTED_FILE, document)  # what read_spec holds sweep.json to on a resume
    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", str(STATE_PERIOD_S))
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: Tune prints nothing of its own
    if local:
        record_session(out_dir)
        start_reaper(out_dir)  # a SIGKILLed driver's embedded Ray is reaped (deploy/job/process/session.py)


def _tuner(spec: SweepSpec, out_dir: Path, resume: bool, base: Config, scale: float, tracking_env, narrator):
    """Ray Tune's Tuner of the sweep's trials (a resumed sweep's from its saved state), said in one line."""
    from ray import tune

    trainable = tune.with_resources(
        tune.with_parameters(
            run_trial, spec_json=spec.to_json(), scale=scale, out_dir=str(out_dir), tracking_env=tracking_env
        ),
        tune.PlacementGroupFactory(trial_bundles(base, scale), strategy="STRICT_PACK"),
    )
    if resume:
        tuner = tune.Tuner.restore(str(out_dir), trainable=trainable, resume_unfinished=True, resume_errored=False)
        narrator.say(f"resuming {out_dir}: finished trials are kept, unfinished ones start again")
        return tuner
    metric, mode = METRICS[spec.metric]
    run_config = tune.RunConfig(
        name=out_dir.name,
        storage_path=str(out_dir.parent),
        verbose=0,
        callbacks=[narrator.make()],
        failure_config=tune.FailureConfig(max_failures=0, fail_fast=False),
    )
    tune_config = tune.TuneConfig(
        metric=metric,
        mode=mode,
        num_samples=spec.trials,
        max_concurrent_trials=spec.concurrent,
        scheduler=_scheduler(spec),
        search_alg=_searcher(spec),
        trial_dirname_creator=_trial_dirname,
    )
    each = " + ".join(f"{b['CPU']:.2g} CPU" for b in trial_bundles(base, scale))
    narrator.say(
        f"{spec.trials} trials of {base.env.id}, {spec.budget_s:g} s each, "
        f"{spec.scheduler} scheduler, {spec.search} search; each trial reserves {each}; in {out_dir}"
    )
    return tune.Tuner(trainable, param_space=to_tune(spec.space), run_config=run_config, tune_config=tune_config)


def _write_results(spec: SweepSpec, rows: list[dict], out_dir: Path, tracking) -> None:
    """trials.csv and the best trial's config, handed to the sweep's tracker."""
    try:
        write_trials(rows, out_dir / TRIALS_FILE, spec)
        best = best_row(spec, rows)
        if best is not None:
            write_best(spec, best, out_dir / BEST_FILE)
    except OSError as e:  # a full disk, or a FIFO or link planted meanwhile (UnsafeFile): the sweep fails in one line
        tracking.finish([], failed=True)
        raise RunDirError(f"{out_dir}: cannot write the sweep's results ({e})") from None
    tracking.finish([out_dir / TRIALS_FILE, out_dir / BEST_FILE])


def _about(spec: SweepSpec) -> dict:
    """A sweep's settings as its tracker's params."""
    return {
        "sweep": {k: getattr(spec, k) for k in ("trials", "scheduler", "search", "metric", "budget_s", "seed")},
        "space": {p.key: p.describe() for p in spec.space},
    }


def trial_rows(spec: SweepSpec, trials: list, out_dir: Path) -> list[dict]:
    """One row per Tune trial: its values, status, best eval, time to target, nodes, run directory."""
    rows: list[dict] = []
    for trial in trials:
        last = dict(trial.last_result or {})
        name = _trial_dirname(trial)
        params = {p.key: (trial.config or {}).get(p.key) for p in spec.space}
        error = ""
        if trial.status == "ERROR":
            status, error = "failed", _error_line(trial)
        elif trial.status != "TERMINATED":
            status = "unfinished"  # pending, or running when the sweep was interrupted: a resume runs it
        elif last.get("final"):
            status = str(last.get("stop_reason"))
        else:
            status = "stopped early"  # by the scheduler
        reported = last if "best_eval_return" in last else {}
        rows.append(
            {
                "trial": name,
                **params,
                "status": status,
                "best_eval_return": reported.get("best_eval_return"),
                "time_to_solve_s": reported.get("time_to_solve_s"),
                "env_steps": reported.get("env_steps"),
                "trial_s": reported.get("time_total_s"),
                "nodes": reported.get("nodes") or reported.get("node_ip") or "",
                "run_dir": str(Path(out_dir) / name / RUN_SUBDIR),
                "error": error,
            }
        )
    rows.sort(key=lambda r: r["trial"])
    return rows


def best_row(spec: SweepSpec, rows: list[dict]) -> dict | None:
    """The best trial: solved before unsolved; then the metric (time to the
    target, or best evaluation), the other as the tie-break."""
    candidates = [r for r in rows if r["best_eval_return"] is not None]
    if not candidates:
        return None

    def key(r):
        solved = r["time_to_solve_s"] is not None
        t = r["time_to_solve_s"] if solved else math.inf
        if spec.metric == "time_to_solve":
            return (not solved, t, -r["best_eval_return"])
        return (-r["best_eval_return"], not solved, t)

    return min(candidates, key=key)


def _cell(v) -> str:
    if v is None:
        return ""
    return repr(v) if isinstance(v, float) else str(v)  # exact: best.toml's values are these


def write_trials(rows: list[dict], path: Path, spec: SweepSpec) -> None:
    columns = [
        "trial",
        *[p.key for p in spec.space],
        "status",
        "best_eval_return",
        "time_to_solve_s",
        "env_steps",
        "trial_s",
        "nodes",
        "run_dir",
        "error",
    ]
    import io

    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(columns)
    for r in rows:
        writer.writerow([_cell(r.get(c)) for c in columns])
    write_atomic(path, buf.getvalue().encode())


def write_best(spec: SweepSpec, row: dict, path: Path) -> None:
    """The best trial's config as a TOML file `qfleet train` takes as it is:
    the base config's document with the trial's values set."""
    try:
        import tomli_w
    except ImportError:
        raise RefusedInput("best.toml needs tomli-w: pip install 'qfleet[tune]'") from None
    values = {p.key: row[p.key] for p in spec.space}
    document = apply_overrides(spec.base, overrides_of(values))
    from_dict(document)  # what is written is a config qfleet takes
    solved = f"solved at {row['time_to_solve_s']:.1f} s" if row["time_to_solve_s"] is not None else "not solved"
    header = (
        f"# qfleet tune: the best of a sweep ({row['trial']}: best eval {row['best_eval_return']:.1f}, {solved}).\n"
        f"# Base config: {spec.config_path}; set by the sweep: {', '.join(overrides_of(values))}\n"
        f"# Each trial ran with run.max_wall_s = {spec.budget_s:g}; this file keeps the base config's budget.\n"
    )
    write_atomic(path, (header + tomli_w.dumps(document)).encode())


def table(rows: list[dict], spec: SweepSpec) -> str:
    """The trials as a terminal table."""
    columns = ["trial", *[p.key for p in spec.space], "status", "best_eval_return", "time_to_solve_s", "trial_s"]
    heads = {"best_eval_return": "best eval", "time_to_solve_s": "solved at s", "trial_s": "trial s"}
    cells = [[heads.get(c, c) for c in columns]]
    for r in rows:
        cells.append([f"{r[c]:.4g}" if isinstance(r.get(c), float) else _cell(r.get(c)) for c in columns])
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in cells)
