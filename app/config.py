"""The validated config: a flat mapping from parameter keys to values, loaded from and saved to
`tracktune.yaml`. Every rule comes from `app.params.PARAMS`.

Errors are collected, not raised one at a time: a `ConfigError` lists every bad key with the
value it got and the range it allows.
"""

from __future__ import annotations

import difflib
import errno
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml

from paths import ALIASES_REFUSED, INLINE_COLUMNS, NoAliasLoader, yaml_position
from solvers import get_model

from .params import DEFAULTS, FILE_SHAPE, PARAMS, Param, bound_text

VERSION = 1
MAX_CONFIG_BYTES = 4_000_000  # 20,000 inline path points with speed and half-widths fit
IGNORED_SECTIONS = ("results", "provenance")  # written for people to read (export, tune), ignored on load
# one rule for booleans, wherever they come from (YAML 1.1 reads yes/on as true but 1 as a number)
BOOLEAN_WORDS = {"true": True, "yes": True, "on": True, "1": True}
BOOLEAN_WORDS |= {"false": False, "no": False, "off": False, "0": False}


class ConfigError(ValueError):
    """One or more invalid settings; `errors` is a list of `(key, message)`."""

    def __init__(self, errors: list[tuple[str, str]]):
        self.errors = errors
        super().__init__("\n".join(f"{key}: {message}" for key, message in errors))


def _suggest(key: str) -> str:
    close = difflib.get_close_matches(key, list(PARAMS) + ["version", *IGNORED_SECTIONS], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def coerce(param: Param, value: Any) -> Any:
    """The value converted to the parameter's type, or `ValueError` with the reason."""
    if value is None:
        if param.nullable:
            return None
        raise ValueError(f"a value is required (null, or an empty box, is not allowed); expected {param.kind} in "
                         f"{param.range_text()}")  # fmt: skip
    if param.kind == "bool":
        if isinstance(value, bool):
            return value
        word = str(value).strip().lower() if isinstance(value, int | str) else None
        if word in BOOLEAN_WORDS:
            return BOOLEAN_WORDS[word]
        raise ValueError(f"{value!r} is not a boolean; allowed: {param.range_text()}")
    if param.kind == "choice":
        if isinstance(value, str) and value in param.choices:
            return value
        close = difflib.get_close_matches(str(value), param.choices, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"{value!r} is not {param.range_text()}{hint}")
    if param.kind == "text":
        if isinstance(value, str) and value.strip():
            return value
        raise ValueError(f"{value!r} is not a non-empty string")
    if param.kind == "points":
        return _points(param, value)
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise ValueError(f"{value!r} is not a number; allowed: {param.range_text()}")
    try:
        number = float(value)  # YAML 1.1 reads 1e-6 as a string
    except ValueError:
        raise ValueError(f"{value!r} is not a number; allowed: {param.range_text()}") from None
    if not math.isfinite(number):
        raise ValueError(f"{value!r} is not finite; allowed: {param.range_text()}")
    if param.kind == "int":
        if number != int(number):
            raise ValueError(f"{value!r} is not a whole number; allowed: {param.range_text()}")
        number = int(number)
    if not param.min <= number <= param.max:  # shown as typed reads: 25000 (not 25000.0), -5, 1e+09
        shown = str(number) if param.kind == "int" else bound_text(number)
        raise ValueError(f"{shown} is out of range; allowed: {param.range_text()}")
    return number


def _points(param: Param, value: Any) -> tuple[tuple[float, ...], ...]:
    """`[[x, y], ...]` (or rows with the speed and half-widths, `paths.INLINE_COLUMNS`) as an
    immutable tuple of float tuples (hashable, like every config value)."""
    if not isinstance(value, list | tuple):
        raise ValueError(f"{str(value)[:40]!r} is not {param.range_text()}")
    if not param.min <= len(value) <= param.max:
        raise ValueError(f"has {len(value)} points; allowed: {param.range_text()}")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, list | tuple) or len(row) not in INLINE_COLUMNS:
            raise ValueError(f"point {i} is not a row of 2 to 5 numbers [x, y, ...]")
        if len(row) != len(value[0]):
            raise ValueError(f"point {i} has {len(row)} values, point 0 has {len(value[0])}")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in row):
            raise ValueError(f"point {i}: every value must be a finite number")
        rows.append(tuple(float(v) for v in row))
    return tuple(rows)


class Config(Mapping[str, Any]):
    """An immutable, valid config: `config["cost.Q.x"]`. Build with `Config.from_mapping`,
    `load_yaml` or `config.replace(...)`; all of them validate."""

    def __init__(self, values: Mapping[str, Any] | None = None):
        merged = dict(DEFAULTS)
        errors: list[tuple[str, str]] = []
        for key, value in (values or {}).items():
            if key not in PARAMS:
                errors.append((key, f"unknown setting{_suggest(key)}"))
                continue
            try:
                merged[key] = coerce(PARAMS[key], value)
            except ValueError as exc:
                errors.append((key, str(exc)))
        if (
            not errors
            and merged["path.shape"] == FILE_SHAPE
            and merged["path.file"] is None
            and merged["path.points"] is None
        ):
            errors.append(("path.file", "required when path.shape is 'file' (or give path.points)"))
        by_speed = merged["path.speed"] > 0 or merged["path.speed_profile"] != "constant"
        if not errors and merged["path.shape"] != FILE_SHAPE and merged["path.waypoints"] is None and not by_speed:
            errors.append(
                (
                    "path.waypoints",
                    "null is only allowed for path.shape 'file' or with path.speed; allowed: "
                    + PARAMS["path.waypoints"].range_text(),
                )
            )
        if not errors and merged["mpc.enabled"]:
            delay = get_model(merged["model"]).pose_delay()
            if merged["mpc.horizon"] < delay:
                errors.append(
                    (
                        "mpc.horizon",
                        f"{merged['mpc.horizon']} cannot see the pose: {merged['model']}'s controls reach it "
                        f"after {delay} steps; allowed: {delay} or more",
                    )
                )
        if errors:
            raise ConfigError(errors)
        self._values = merged

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Config) and self._values == other._values

    def __hash__(self) -> int:
        return hash(tuple(self._values.items()))

    def __repr__(self) -> str:
        changed = {k: v for k, v in self._values.items() if v != DEFAULTS[k]}
        return f"Config({changed})"

    def replace(self, updates: Mapping[str, Any]) -> Config:
        """A new config with `updates` applied (validated together). Updates that switch
        `path.shape` to 'file' use the file as given (`path.waypoints` null, as an upload does)
        unless they set `path.waypoints` too: the previous shape's count is not the file's."""
        return Config({**self._values, **_file_as_given(self["path.shape"], updates)})

    def section(self, prefix: str) -> dict[str, Any]:
        """`{"x": 10, ...}` for `prefix="cost.Q"`."""
        start = prefix + "."
        return {
            k[len(start) :]: v for k, v in self._values.items() if k.startswith(start) and "." not in k[len(start) :]
        }

    def nested(self) -> dict[str, Any]:
        """The YAML document: nested sections, `version` first."""
        doc: dict[str, Any] = {"version": VERSION}
        for key, value in self._values.items():
            node = doc
            *parents, leaf = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = [list(p) for p in value] if PARAMS[key].kind == "points" and value else value
        return doc

    @classmethod
    def from_nested(cls, doc: Any, source: str = "(top level)") -> Config:
        """Validate a parsed YAML document (None: no settings) over the defaults; unknown keys, wrong
        types and ranges are errors. `source` names a document that is not a mapping (e.g. a CSV file
        given as a config)."""
        if doc is None:
            doc = {}
        if not isinstance(doc, dict):
            raise ConfigError([(source, f"expected a mapping of sections, got {type(doc).__name__}")])
        flat, errors = _flatten(doc)
        version = doc.get("version", VERSION)
        if version != VERSION:
            errors.append(("version", f"{version!r} is not supported; allowed: {VERSION}"))
        try:
            config = cls(_file_as_given(DEFAULTS["path.shape"], flat))
        except ConfigError as exc:
            errors += exc.errors
        if errors:
            raise ConfigError(errors)
        return config


def _file_as_given(shape: str, updates: Mapping[str, Any]) -> Mapping[str, Any]:
    """`updates` to a config whose `path.shape` is `shape`: when they switch it to 'file' without
    setting `path.waypoints`, with `path.waypoints` null, so the waypoint file is used as given (the
    previous shape's waypoint count is not the file's)."""
    if updates.get("path.shape") == FILE_SHAPE and shape != FILE_SHAPE and "path.waypoints" not in updates:
        return {**updates, "path.waypoints": None}
    return updates


_SECTIONS = {key.rsplit(".", i)[0] for key in PARAMS for i in range(1, key.count(".") + 1)}


def _flatten(doc: dict, prefix: str = "") -> tuple[dict[str, Any], list[tuple[str, str]]]:
    flat: dict[str, Any] = {}
    errors: list[tuple[str, str]] = []
    for name, value in doc.items():
        key = f"{prefix}{name}"
        if not isinstance(name, str):
            errors.append((key, "keys must be strings"))
        elif not prefix and name in ("version", *IGNORED_SECTIONS):
            continue
        elif key in PARAMS:
            if isinstance(value, dict | list) and not (PARAMS[key].kind == "points" and isinstance(value, list)):
                errors.append(
                    (key, f"expected a single value, got a {type(value).__name__}; allowed: {PARAMS[key].range_text()}")
                )
            else:
                flat[key] = value
        elif key in _SECTIONS:
            if isinstance(value, dict):
                sub_flat, sub_errors = _flatten(value, key + ".")
                flat.update(sub_flat)
                errors += sub_errors
            else:
                errors.append((key, f"expected a section (mapping), got {value!r:.40}"))
        else:
            errors.append((key, f"unknown setting{_suggest(key)}"))
    return flat, errors


def parse_yaml(data: bytes | str, source: str = "config") -> Config:
    """A config from YAML text; `ConfigError` for anything unreadable or invalid."""
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError([(source, f"file is larger than {MAX_CONFIG_BYTES} bytes")])
    if isinstance(data, bytes):
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError([(source, f"not UTF-8 text (byte {exc.start})")]) from None
    try:
        doc = yaml.load(data, Loader=NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError([(source, _yaml_problem(exc))]) from None
    except RecursionError:
        raise ConfigError([(source, "nested too deeply")]) from None
    if doc is None:
        raise ConfigError([(source, "is empty: no settings (an empty config is not applied)")])
    return Config.from_nested(doc, source)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """What the parser found wrong and where (line, column), without quoting the text; an alias as the
    track files say it (`ALIASES_REFUSED`)."""
    position = yaml_position(exc)
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None) or "unreadable"
    problem = problem if problem == ALIASES_REFUSED else f"not valid YAML: {problem}"
    return problem if position is None else f"{problem} at line {position[0]}, column {position[1]}"


def load_yaml(path: str | Path) -> Config:
    """A config from a YAML file."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError([(str(path), f"cannot read ({exc.strerror or exc})")]) from None
    return parse_yaml(data, str(path))


def dump_yaml(
    config: Config, results: Mapping[str, Any] | None = None, provenance: Mapping[str, Any] | None = None
) -> str:
    """The full resolved config as YAML, with a `results` and a `provenance` section when given."""
    doc = config.nested()
    if results is not None:
        doc["results"] = dict(results)
    if provenance is not None:
        doc["provenance"] = dict(provenance)
    # block style, each list of numbers on one line (a track of 4,000 points is 4,000 lines, not 16,000)
    return yaml.dump(doc, Dumper=_Dumper, sort_keys=False, default_flow_style=False)


class _Dumper(yaml.SafeDumper):
    """Block style, but a list of plain numbers (a point `[x, y, ...]`, a pair of limits) on one line."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=bool(data) and numbers)


_Dumper.add_representer(list, _represent_list)



def _existing_mode(path: Path) -> int:
    """The file's current permission bits, or for a new file what the umask allows (0644 under 022)."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        return 0o666 & ~_umask()


def _umask() -> int:
    """The process's umask, read without changing it where Linux shows it (setting it, even
    briefly, would race with other threads creating files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


TEMP_EXTRA = len("..") + 8 + len(".tmp")  # `_temp_file`'s name is `.NAME.<8 random characters>.tmp`


def _temp_file(path: Path) -> tuple[int, str]:
    """The temporary file `write_atomically` writes beside `path` first: `(fd, its name)`."""
    return tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)


def write_problem(path: str | Path) -> str | None:
    """Why `write_atomically(path, ...)` would fail (its folder missing, a folder at `path`, a name too
    long, a folder that takes no file), or None; it creates and removes the temporary file the write
    begins with, so that a caller can refuse before any work."""
    path = Path(path)
    try:
        if not path.parent.is_dir():
            return f"folder {path.parent} does not exist"
        if path.is_dir():
            return f"{path} is a folder; expected a file name"
        fd, probe = _temp_file(path)
    except OSError as exc:
        if exc.errno == errno.ENAMETOOLONG:
            try:
                longest = os.pathconf(path.parent, "PC_NAME_MAX") - TEMP_EXTRA
            except (OSError, ValueError):
                longest = 255 - TEMP_EXTRA
            return (f"the file name has {len(os.fsencode(path.name))} bytes; at most {longest} fit here (the file is"
                    f" written through a temporary one {TEMP_EXTRA} bytes longer)")  # fmt: skip
        return f"cannot write {path}: no file can be created in {path.parent} ({exc.strerror or exc})"
    os.close(fd)
    os.unlink(probe)
    return None


def write_atomically(path: str | Path, text: str | bytes, backup: bool = True) -> Path | None:
    """Write `text` (UTF-8) or bytes to `path` through a temp file and a rename, so a failed write
    leaves the old file intact. An existing file is first copied to `<path>.bak` (returned). The file
    keeps the old file's permissions; a new one gets the umask's (like `open`)."""
    path = Path(path)
    fd, tmp = _temp_file(path)
    try:
        os.chmod(tmp, _existing_mode(path))  # mkstemp makes it owner-only
        with os.fdopen(fd, "wb") as f:
            f.write(text.encode("utf-8") if isinstance(text, str) else text)
            f.flush()
            os.fsync(f.fileno())
        backup_path = None
        if backup and path.exists():
            backup_path = path.with_name(path.name + ".bak")
            shutil.copy2(path, backup_path)
        os.replace(tmp, path)
        return backup_path
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_yaml(
    path: str | Path,
    config: Config,
    results: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> Path | None:
    """Save the config (and results, provenance) atomically; returns the backup path if one was made."""
    return write_atomically(path, dump_yaml(config, results, provenance))
