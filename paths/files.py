"""Track files as they are published: delimited text (CSV, semicolons, tabs or whitespace, `#`
comments, a header naming the columns) and YAML (a list of `[x, y]` rows, or a ROS
`nav_msgs/Path` dump with `poses[].pose.position.{x, y}`).

`parse_track` / `load_track` give a `Track`: the points `(N, 2)` in the file's units and its
other columns by (lower-case) name. Errors name the file, the line and what was expected, and
never quote the file's content (the file may be a server file someone points the dashboard at).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import yaml

from .shapes import PathError, check_waypoints

MAX_FILE_BYTES = 5_000_000
X_NAMES = ("x", "x_m")
Y_NAMES = ("y", "y_m")
SPEED_NAMES = ("v", "vx_mps", "speed", "v_mps")  # the first present is the speed column, m/s
RIGHT_WIDTH, LEFT_WIDTH = "w_tr_right_m", "w_tr_left_m"  # distance to the right / left track edge, m
YAML_SUFFIXES = (".yaml", ".yml")


ALIASES_REFUSED = "YAML aliases (*name) are refused"


class NoAliasLoader(yaml.SafeLoader):
    """safe_load without aliases (no 'billion laughs' expansion): an alias is a `ComposerError` whose
    problem is `ALIASES_REFUSED`."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, ALIASES_REFUSED, event.start_mark)
        return super().compose_node(parent, index)


def yaml_position(exc: yaml.YAMLError) -> tuple[int, int] | None:
    """Where the YAML parser found `exc`'s problem: `(line, column)`, both counted from 1, or None
    when the error carries no position."""
    mark = getattr(exc, "problem_mark", None)
    return None if mark is None else (mark.line + 1, mark.column + 1)


def frozen(a: np.ndarray) -> np.ndarray:
    """A read-only float copy of `a`."""
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Track:
    """A path as read from a file: `points: (N, 2)` (file units, m once scaled) and the file's
    other columns by lower-case name (`(N,)` each, read-only). `source` names the file."""

    points: np.ndarray
    columns: Mapping[str, np.ndarray] = field(default_factory=dict)
    source: str = "waypoints"

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", frozen(self.points))
        object.__setattr__(self, "columns", MappingProxyType({k: frozen(v) for k, v in self.columns.items()}))

    @property
    def speed_column(self) -> str | None:
        """The name of the speed column (m/s), if the file has one."""
        return next((name for name in SPEED_NAMES if name in self.columns), None)

    @property
    def speeds(self) -> np.ndarray | None:
        """`(N,)` m/s from the speed column, or None."""
        name = self.speed_column
        return None if name is None else self.columns[name]

    @property
    def half_widths(self) -> np.ndarray | None:
        """`(N, 2)` m: distance to the right and to the left track edge, or None."""
        if RIGHT_WIDTH in self.columns and LEFT_WIDTH in self.columns:
            return np.column_stack([self.columns[RIGHT_WIDTH], self.columns[LEFT_WIDTH]])
        return None

    def scaled(self, factor: float) -> Track:
        """Coordinates and half-widths times `factor` (speeds are scaled separately)."""
        lengths = {RIGHT_WIDTH, LEFT_WIDTH, "s_m"}
        columns = {k: v * factor if k in lengths else v for k, v in self.columns.items()}
        return Track(self.points * factor, columns, self.source)

    def rows(self) -> tuple[tuple[float, ...], ...]:
        """The inline form (`path.points`): `[x, y]`, `[x, y, v]`, `[x, y, w_right, w_left]` or
        `[x, y, v, w_right, w_left]` rows, with only the columns the path uses."""
        parts = [self.points]
        if self.speeds is not None:
            parts.append(self.speeds[:, None])
        if self.half_widths is not None:
            parts.append(self.half_widths)
        return tuple(tuple(float(v) for v in row) for row in np.hstack(parts))

    @classmethod
    def from_rows(cls, rows: Sequence[Sequence[float]], source: str = "path.points") -> Track:
        """The inverse of `rows()`: rows of 2 to 5 numbers, all of one length."""
        arr = np.asarray(rows, dtype=float)
        if arr.ndim != 2 or arr.shape[1] not in INLINE_COLUMNS:
            raise PathError(f"{source}: rows must all be [x, y] with 0 to 3 extra values")
        names = INLINE_COLUMNS[arr.shape[1]]
        return cls(check_waypoints(arr[:, :2]), {n: arr[:, 2 + i] for i, n in enumerate(names)}, source)


INLINE_COLUMNS = {2: (), 3: ("v",), 4: (RIGHT_WIDTH, LEFT_WIDTH), 5: ("v", RIGHT_WIDTH, LEFT_WIDTH)}


DECIMAL_COMMA_SEPARATORS = (";", "\t")  # columns split by these may write 1,5 for 1.5 (a spreadsheet's export)
DECIMAL_COMMA = re.compile(r"[-+]?\d*,\d+(?:[eE][-+]?\d+)?")  # 1,5 or -0,25e3 (no '.': no thousands separators)
DECIMAL_COMMA_HINT = " (decimal commas? with 1,5 for 1.5 the columns must be separated by ';' or tabs)"
THOUSANDS_HINT = " (thousands separators are not read: write 691000.5, not 691.000,5 or 691,000.5)"


def _delimiter(line: str) -> str | None:
    """The column separator of a data line: `;`, `,` or tab, or None for whitespace. A line with commas and
    tabs is tab-separated where its tab-separated cells are decimal-comma numbers and its comma-separated
    ones are not numbers (`0,5<tab>1,5`), else comma-separated (`0.5,<tab>1.5`)."""
    if ";" in line:
        return ";"
    if "," in line:
        tabbed = "\t" in line and all(_number(c, "\t") is not None for c in _cells(line, "\t"))
        return "\t" if tabbed and any(_number(c) is None for c in _cells(line, ",")) else ","
    return "\t" if "\t" in line else None


def _thousands(cell: str) -> bool:
    """Whether `cell` looks like a number written with thousands separators (`691.000,5`, `691,000.5`)."""
    return bool(re.fullmatch(r"[-+]?[\d.,]*\d", cell)) and "." in cell and "," in cell


def _cells(line: str, sep: str | None) -> list[str]:
    return [c.strip() for c in (line.split(sep) if sep else line.split())]


def _number(cell: str, sep: str | None = None) -> float | None:
    """`cell` as a number, None if it is not one; in columns split by a `DECIMAL_COMMA_SEPARATORS`
    `sep`, a decimal comma (`DECIMAL_COMMA`) reads as a point."""
    if sep in DECIMAL_COMMA_SEPARATORS and "," in cell:
        if not DECIMAL_COMMA.fullmatch(cell):
            return None
        cell = cell.replace(",", ".")
    try:
        return float(cell)
    except ValueError:
        return None


def _column_names(cells: list[str]) -> list[str]:
    names = []
    for cell in cells:
        name = re.sub(r"\s+", "_", cell.strip().strip("\"'").lower())
        names.append(re.sub(r"\[.*\]$", "", name).strip("_") or f"column{len(names) + 1}")
    return names


def _parse_delimited(text: str, source: str) -> Track:
    lines = text.splitlines()
    header: tuple[int, str] | None = None  # (line number, text) of the last comment / name line
    first = None
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            header = (number, line.lstrip("#").strip())
            continue
        line_sep = _delimiter(line)
        first_cell = _cells(line, line_sep)[0]
        if _number(first_cell, line_sep) is None:
            if _thousands(first_cell):
                raise PathError(f"{source}, line {number}: expected a number in column 1{THOUSANDS_HINT}")
            if header is not None and not lines[header[0] - 1].lstrip().startswith("#"):
                raise PathError(f"{source}, line {number}: expected numbers (only one header line is allowed)")
            header = (number, line)
            continue
        first = number
        break
    if first is None:
        raise PathError(f"{source}: no data lines (expected rows of numbers, x and y first or named in a header)")
    sep = _delimiter(lines[first - 1].strip())
    width = len(_cells(lines[first - 1].strip(), sep))
    names = [f"column{j + 1}" for j in range(width)]
    if header is not None:
        header_cells = _cells(header[1], sep)
        doubled = sep == "," and width == 2 * len(header_cells)  # a decimal comma splits every number in two
        if len(header_cells) == width:
            names = _column_names(header_cells)
        elif doubled and set(_column_names(header_cells)) & set(X_NAMES):
            raise PathError(  # `# x_m,y_m` over `0,5,1,5`: read as four columns, x and y would be wrong
                f"{source}, line {first}: {width} values where the header (line {header[0]}) names "
                f"{len(header_cells)}{DECIMAL_COMMA_HINT}"
            )
        elif not lines[header[0] - 1].lstrip().startswith("#"):
            hint = DECIMAL_COMMA_HINT if doubled else ""
            raise PathError(
                f"{source}, line {header[0]}: the header names {len(header_cells)} columns but line {first} has "
                f"{width}{hint}"
            )
    if width < 2:
        raise PathError(f"{source}, line {first}: expected at least 2 values (x, y), got {width}")
    x_col = next((names.index(n) for n in X_NAMES if n in names), None)
    y_col = next((names.index(n) for n in Y_NAMES if n in names), None)
    if x_col is None or y_col is None:
        x_col, y_col = 0, 1  # unnamed: the first two columns
    rows, row_lines = [], []
    for number in range(first, len(lines) + 1):
        line = lines[number - 1].strip()
        if not line or line.startswith("#"):
            continue
        cells = _cells(line, sep)
        if len(cells) != width:
            raise PathError(f"{source}, line {number}: expected {width} values like line {first}, got {len(cells)}")
        row = []
        for j, cell in enumerate(cells):
            value = _number(cell, sep)
            if value is None:
                hint = DECIMAL_COMMA_HINT if sep == "," and re.fullmatch(r"[-+]?\d+\s+[-+]?\d+", cell) else ""
                hint = THOUSANDS_HINT if _thousands(cell) else hint
                raise PathError(f"{source}, line {number}: expected a number in column {j + 1}{hint}")
            row.append(value)
        rows.append(row)
        row_lines.append(number)
    data = np.array(rows, dtype=float)
    columns = {}
    for j, name in enumerate(names):
        if j not in (x_col, y_col) and name not in columns:
            columns[name] = data[:, j]
    return _track(data[:, [x_col, y_col]], columns, source, row_lines)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _parse_yaml(text: str, source: str) -> Track:
    try:
        docs = [d for d in yaml.load_all(text, Loader=NoAliasLoader) if d is not None]  # noqa: S506 - SafeLoader
    except yaml.YAMLError as exc:
        position = yaml_position(exc)
        where = f", line {position[0]}" if position is not None else ""
        problem = ALIASES_REFUSED if getattr(exc, "problem", None) == ALIASES_REFUSED else "not valid YAML"
        raise PathError(f"{source}{where}: {problem}") from None
    except RecursionError:
        raise PathError(f"{source}: nested too deeply") from None
    data = docs[0] if docs else None
    if isinstance(data, dict) and "poses" in data:  # ROS nav_msgs/Path
        poses = data["poses"]
        if not isinstance(poses, list):
            raise PathError(f"{source}: 'poses' must be a list of poses (nav_msgs/Path)")
        rows = []
        for i, pose in enumerate(poses):
            try:
                position = pose["pose"]["position"]
                x, y = position["x"], position["y"]
            except (TypeError, KeyError):
                raise PathError(f"{source}: poses[{i}]: expected pose.position.x and pose.position.y") from None
            if not (_is_number(x) and _is_number(y)):
                raise PathError(f"{source}: poses[{i}].pose.position: x and y must be numbers")
            rows.append([x, y])
        return _track(np.array(rows, dtype=float).reshape(-1, 2), {}, source)
    if not isinstance(data, list) or not all(isinstance(p, list | tuple) for p in data):
        raise PathError(f"{source}: expected a YAML list of [x, y] rows or a nav_msgs/Path (poses: ...)")
    for i, p in enumerate(data):
        if len(p) != 2:
            raise PathError(f"{source}, point {i + 1}: expected 2 values [x, y], got {len(p)}")
        text = next((v for v in p if not _is_number(v)), None)
        if text is not None:
            hint = ""
            if isinstance(text, str) and _number(text) is not None:  # YAML 1.1 reads 1e7 (no dot) as text
                hint = f" ({text!r} is text to YAML: write it with a dot and a signed exponent, e.g. 1.0e+7)"
            raise PathError(f"{source}, point {i + 1}: every coordinate must be a number{hint}")
    return _track(np.array(data, dtype=float).reshape(-1, 2), {}, source)



def _track(points: np.ndarray, columns: dict, source: str, lines: list[int] | None = None) -> Track:
    """Check the values (errors name the data line, or for YAML the point, counted from 1) and build the track."""

    def where(i: int) -> str:
        return f"line {lines[i]}" if lines is not None else f"point {i + 1}"

    try:
        points = check_waypoints(points, where)
    except PathError as exc:
        message = str(exc)
        raise PathError(f"{source}{', ' if message.startswith(('line ', 'point ')) else ': '}{message}") from None
    for name, values in columns.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size and name in (*SPEED_NAMES, RIGHT_WIDTH, LEFT_WIDTH):
            raise PathError(f"{source}, {where(bad[0])}: column {name!r} must be finite")
    return Track(points, columns, source)


def parse_track(text: str, fmt: str, source: str = "waypoints") -> Track:
    """A `Track` from file text; `fmt` is "yaml" or "text" (delimited; "csv" is the same)."""
    if fmt == "yaml":
        return _parse_yaml(text, source)
    if fmt in ("text", "csv"):
        return _parse_delimited(text, source)
    raise PathError(f"{source}: unknown waypoint format; allowed: text (csv, tsv, ...), yaml")


def file_format(name: str) -> str:
    """ "yaml" for `.yaml` / `.yml`, else "text" (delimited)."""
    return "yaml" if Path(name).suffix.lower() in YAML_SUFFIXES else "text"


def decode(data: bytes, source: str) -> str:
    """The text of a file's bytes (UTF-8, a BOM allowed), or a `PathError`."""
    if len(data) > MAX_FILE_BYTES:
        raise PathError(f"{source}: larger than {MAX_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise PathError(f"{source}: not UTF-8 text") from None


def load_track(path: str | Path) -> Track:
    """A `Track` from a file; YAML by its `.yaml` / `.yml` extension, delimited text otherwise."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise PathError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
        data = path.read_bytes()
    except OSError as exc:
        raise PathError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    return parse_track(decode(data, str(path)), file_format(path.name), str(path))


def parse_waypoints(text: str, fmt: str, source: str = "waypoints") -> np.ndarray:
    """Waypoints `(N, 2)` in file units from file text (`parse_track(...).points`)."""
    return parse_track(text, fmt, source).points


def load_waypoints(path: str | Path) -> np.ndarray:
    """Waypoints `(N, 2)` from a file, exactly as given (`load_track(path).points`)."""
    return load_track(path).points
