"""What the dashboard's browser may do with this machine's files.

The browser is not the server's user: Save writes only plain `.yaml`/`.yml` file names inside one
save folder, and a `path.file` that comes from the browser (typed, or inside an uploaded config)
is read only from inside one data folder, then kept inline in `path.points`. A dashboard exposed
beyond this machine (`serve --allow-remote`) gets neither: downloads and uploads only.
The CLI's own commands are the user's shell and read and write wherever they are told.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from .config import Config, ConfigError
from .params import FILE_SHAPE

SAVE_SUFFIXES = (".yaml", ".yml")
MAX_PATH_FILE_BYTES = 5_000_000
TUNNEL_HINT = "ssh -L 8080:127.0.0.1:8080 HOST"  # the safe way to reach a dashboard on another machine


class AccessError(ValueError):
    """A file operation the browser is not allowed; the message says what is allowed."""


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine can reach: `localhost`, 127.0.0.0/8, ::1."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve to anything


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path`, with every symlink followed, stays inside `folder` (resolved)."""
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class FileAccess:
    """The browser's reach into this machine's files: `save_dir` (None: Save is off) and
    `data_dir` for server-side `path.file` (None: server paths are off)."""

    save_dir: Path | None
    data_dir: Path | None

    @classmethod
    def local(cls, save_dir: Path, data_dir: Path | None = None) -> FileAccess:
        """Save into `save_dir`; read path files from `data_dir` (default: the save folder)."""
        return cls(Path(save_dir).resolve(), Path(data_dir if data_dir is not None else save_dir).resolve())

    @classmethod
    def remote(cls) -> FileAccess:
        """A dashboard reachable from other machines: no server files at all."""
        return cls(None, None)

    @property
    def can_save(self) -> bool:
        return self.save_dir is not None

    def save_target(self, name: str) -> Path:
        """The file that Save writes for the typed `name`: a plain `*.yaml`/`*.yml` name inside
        `save_dir`. `AccessError` for anything else (absolute paths, `..`, folders, hidden names,
        symlinks that lead out of the folder)."""
        if self.save_dir is None:
            raise AccessError("saving on the server is off for a dashboard reachable from other machines; use Export")
        name = name.strip()
        allowed = f"a plain file name ending in .yaml or .yml (Save writes into {self.save_dir} only)"
        if not name or any(c in name for c in "/\\\0") or name.startswith(".") or Path(name).name != name:
            raise AccessError(f"{name!r} is not {allowed}")
        if not name.lower().endswith(SAVE_SUFFIXES):
            raise AccessError(f"{name!r} does not end in .yaml or .yml; allowed: {allowed}")
        target = self.save_dir / name
        for path in (target, target.with_name(target.name + ".bak")):  # the backup is written too
            if (path.is_symlink() or path.exists()) and not _inside(path, self.save_dir):
                raise AccessError(f"{path.name!r} leads outside {self.save_dir}; allowed: {allowed}")
            if path.exists() and not path.is_file():
                raise AccessError(f"{path.name!r} is not a file; allowed: {allowed}")
        return target

    def data_file(self, name: str) -> Path:
        """The server file that a browser-given `path.file` names, inside `data_dir`; a
        `ConfigError` naming `path.file` otherwise."""
        if self.data_dir is None:
            raise ConfigError(
                [("path.file", "server paths are off for a dashboard reachable from other machines; upload the file")]
            )
        path = Path(name)
        path = path if path.is_absolute() else self.data_dir / path
        if not _inside(path, self.data_dir):
            raise ConfigError(
                [("path.file", f"only files inside {self.data_dir} can be read; upload the file instead")]
            )
        return path

    def inline_path(self, config: Config) -> Config:
        """`config` with a server-side `path.file` read (from `data_dir` only) into `path.points`,
        so nothing afterwards reads server files; unchanged when there is nothing to read."""
        if config["path.shape"] != FILE_SHAPE or config["path.points"] is not None or config["path.file"] is None:
            return config
        return read_path_file(config, self.data_file(config["path.file"]))


def read_path_file(config: Config, file: Path) -> Config:
    """`config` with the waypoint file `file` read into `path.points` (path.waypoints kept).
    Errors name `path.file` and never echo the file's content."""
    from .session import with_uploaded_path  # session imports the solvers; keep this module light

    try:
        if file.stat().st_size > MAX_PATH_FILE_BYTES:
            raise ConfigError([("path.file", f"{file.name}: larger than {MAX_PATH_FILE_BYTES} bytes")])
        data = file.read_bytes()
    except OSError as exc:
        raise ConfigError([("path.file", f"{file.name}: cannot read ({exc.strerror or 'error'})")]) from None
    try:
        inlined = with_uploaded_path(config, file.name, data)
    except ConfigError as exc:
        raise ConfigError([("path.file", message) for _, message in exc.errors]) from None
    return inlined.replace({"path.file": config["path.file"], "path.waypoints": config["path.waypoints"]})
