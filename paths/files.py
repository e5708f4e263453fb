"""Waypoint files: CSV (`x,y` per line, an optional header line) or YAML (a list of `[x, y]`)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import yaml

from .shapes import PathError, check_waypoints

MAX_FILE_BYTES = 5_000_000


def parse_waypoints(text: str, fmt: str, source: str = "waypoints") -> np.ndarray:
    """Waypoints `(N, 2)` in m from file text; `fmt` is "csv" or "yaml"."""
    if fmt == "yaml":
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise PathError(f"{source}: not valid YAML ({exc})") from None
        if not isinstance(data, list) or not all(isinstance(p, list | tuple) and len(p) == 2 for p in data):
            raise PathError(f"{source}: expected a YAML list of [x, y] pairs")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for p in data for v in p):
            raise PathError(f"{source}: every coordinate must be a number")
        rows = data
    elif fmt == "csv":
        rows = []
        for number, row in enumerate(csv.reader(io.StringIO(text)), start=1):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != 2:
                raise PathError(f"{source}, line {number}: expected 2 values x,y, got {len(row)}")
            try:
                rows.append([float(row[0]), float(row[1])])
            except ValueError:
                if number == 1 and not rows:
                    continue  # a header line
                raise PathError(f"{source}, line {number}: not a number: {','.join(row)!r}") from None
    else:
        raise PathError(f"{source}: unknown waypoint format {fmt!r}; allowed: csv, yaml")
    try:
        return check_waypoints(rows)
    except PathError as exc:
        raise PathError(f"{source}: {exc}") from None


def load_waypoints(path: str | Path) -> np.ndarray:
    """Waypoints `(N, 2)` from a `.csv`, `.yaml` or `.yml` file, used exactly as given."""
    path = Path(path)
    fmt = "yaml" if path.suffix.lower() in (".yaml", ".yml") else "csv"
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise PathError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise PathError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise PathError(f"{path}: not UTF-8 text") from None
    return parse_waypoints(text, fmt, str(path))
