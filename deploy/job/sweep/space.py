"""A sweep's search space: SPACE.toml read, checked against the config schema, and handed to Ray Tune. More: docs/modules.md."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from common.config import apply_overrides, from_dict
from common.errors import RefusedInput
from common.files import UnsafeFile, read_bounded

KINDS = ("choice", "uniform", "loguniform", "randint")
MAX_SPACE_BYTES = 1 << 16


class SweepSpaceError(RefusedInput):
    """A search space that cannot be swept; the message names the key and the problem."""


@dataclass(frozen=True)
class Param:
    key: str  # dotted config key, e.g. "learner.lr"
    kind: str  # one of KINDS
    values: tuple  # choice: the options; the others: (low, high)

    def describe(self) -> str:
        shown = ", ".join(f"{v:g}" if isinstance(v, float) else repr(v) for v in self.values)
        return f"{self.key} {self.kind} [{shown}]"

    def to_dict(self) -> dict:
        return {"key": self.key, "kind": self.kind, "values": list(self.values)}


def toml_value(value) -> str:
    """`value` as the right-hand side of a `--set key=value` (TOML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)  # round-trips exactly; 'inf'/'nan' never get here (checked finite)
    return str(value)


def overrides_of(params: dict) -> list[str]:
    """A trial's sampled values as `--set` overrides."""
    return [f"{key}={toml_value(value)}" for key, value in params.items()]


def read_space(path: str | Path, base: dict) -> list[Param]:
    """SPACE.toml's parameters, each checked against `base` (a parsed config
    document); SweepSpaceError (one line) for anything a trial would be refused."""
    p = Path(path)
    try:
        data = tomllib.loads(read_bounded(p, MAX_SPACE_BYTES, "a search space").decode("utf-8"))
    except FileNotFoundError:
        raise SweepSpaceError(f"{p}: search space file not found") from None
    except (UnsafeFile, IsADirectoryError) as e:
        raise SweepSpaceError(f"{p}: cannot be read as a search space ({e})") from None
    except UnicodeDecodeError:
        raise SweepSpaceError(f"{p}: not a text file (expected UTF-8 TOML)") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepSpaceError(f"{p}: not valid TOML ({e})") from None
    except OSError as e:
        raise SweepSpaceError(f"{p}: cannot read ({e.strerror or e})") from None
    params = parse_space(data, where=str(p))
    check_space(params, base, where=str(p))
    return params


def parse_space(data: dict, where: str = "space") -> list[Param]:
    """The parameters of a parsed SPACE.toml: each leaf a one-key table {kind = [...]}."""
    params: list[Param] = []

    def walk(node: dict, prefix: list[str]) -> None:
        for name, value in node.items():
            path = [*prefix, name]
            key = ".".join(path)
            if not isinstance(value, dict):
                raise SweepSpaceError(
                    f"{where}: {key}: expected a distribution such as {{ choice = [1, 2] }}, got {value!r}"
                )
            kinds = [k for k in value if k in KINDS]
            if kinds and len(value) > 1:
                raise SweepSpaceError(f"{where}: {key}: one distribution per key, got {', '.join(value)}")
            if kinds:
                params.append(_param(key, kinds[0], value[kinds[0]], where))
            elif any(not isinstance(v, dict) for v in value.values()):
                bad = next(k for k, v in value.items() if not isinstance(v, dict))
                if isinstance(value[bad], list):
                    raise SweepSpaceError(f"{where}: {key}.{bad}: unknown distribution (known: {', '.join(KINDS)})")
                raise SweepSpaceError(
                    f"{where}: {key}.{bad}: expected a distribution such as {{ choice = [1, 2] }}, got {value[bad]!r}"
                )
            else:
                walk(value, path)

    walk(data, [])
    if not params:
        raise SweepSpaceError(
            f"{where}: the search space names no parameter (e.g. [learner.lr] loguniform = [1e-4, 1e-2])"
        )
    return params


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _param(key: str, kind: str, values, where: str) -> Param:
    if not isinstance(values, list) or not values:
        raise SweepSpaceError(f"{where}: {key}: {kind} takes a non-empty list, got {values!r}")
    if kind == "choice":
        if len(set(map(repr, values))) != len(values):
            raise SweepSpaceError(f"{where}: {key}: choice lists a value twice: {values!r}")
        return Param(key, kind, tuple(values))
    if len(values) != 2 or not all(_number(v) for v in values):
        raise SweepSpaceError(f"{where}: {key}: {kind} takes [low, high], two finite numbers, got {values!r}")
    low, high = values
    if kind == "randint":
        if not all(isinstance(v, int) for v in values):
            raise SweepSpaceError(f"{where}: {key}: randint takes two integers [low, high), got {values!r}")
        if high - low < 1:
            raise SweepSpaceError(f"{where}: {key}: randint [low, high) needs low < high, got [{low}, {high}]")
        return Param(key, kind, (low, high))
    if not low < high:
        raise SweepSpaceError(f"{where}: {key}: {kind} needs low < high, got [{low:g}, {high:g}]")
    if kind == "loguniform" and low <= 0:
        raise SweepSpaceError(
            f"{where}: {key}: loguniform needs 0 < low < high (it samples the logarithm), got [{low:g}, {high:g}]"
        )
    return Param(key, kind, (float(low), float(high)))


def _extremes(param: Param) -> list:
    if param.kind == "choice":
        return list(param.values)
    if param.kind == "randint":
        return [param.values[0], param.values[1] - 1]  # high is excluded
    return list(param.values)


def check_space(params: list[Param], base: dict, where: str = "space") -> None:
    """Each value a trial can draw, applied to the base config alone, must
    make a valid config (a key the schema knows, of its type, within its
    bounds); the first draw of every parameter together too."""
    for param in params:
        for value in _extremes(param):
            try:
                from_dict(apply_overrides(base, overrides_of({param.key: value})))
            except RefusedInput as e:
                raise SweepSpaceError(f"{where}: {param.key} = {value!r} is refused: {e}") from None
    try:
        from_dict(apply_overrides(base, overrides_of({p.key: _extremes(p)[0] for p in params})))
    except RefusedInput as e:
        raise SweepSpaceError(f"{where}: the lowest value of every parameter together is refused: {e}") from None


def to_tune(params: list[Param]) -> dict:
    """Ray Tune's param_space: one sampled value per dotted key."""
    from ray import tune

    make = {
        "choice": lambda v: tune.choice(list(v)),
        "uniform": lambda v: tune.uniform(*v),
        "loguniform": lambda v: tune.loguniform(*v),
        "randint": lambda v: tune.randint(*v),
    }
    return {p.key: make[p.kind](p.values) for p in params}


def from_record(records: list) -> list[Param]:
    """The parameters as sweep.json keeps them (Param.to_dict), checked again."""
    if not isinstance(records, list):
        raise SweepSpaceError("sweep.json: space: expected a list")
    out = []
    for r in records:
        if not isinstance(r, dict) or not isinstance(r.get("key"), str) or r.get("kind") not in KINDS:
            raise SweepSpaceError(f"sweep.json: space: malformed parameter {r!r}")
        out.append(_param(r["key"], r["kind"], r.get("values"), "sweep.json"))
    return out
