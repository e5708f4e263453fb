"""What the dashboard's browser may do with this machine's files.

The browser is not the server's user: Save writes only plain `.yaml`/`.yml` file names inside one
save folder, and a `path.file` that comes from the browser (typed, or inside an uploaded config)
is read only from inside one data folder, then kept inline in `path.points`. A dashboard exposed
beyond this machine (`serve --allow-remote`) gets neither: downloads and uploads only.
The CLI's own commands are the user's shell and read and write wherever they are told.

Web pages are not the user either: `websocket_allowed` is the rule for the dashboard's WebSocket
handshake (only the dashboard's own page, at a loopback name while it listens on loopback), so a
page of another site open in the same browser cannot read or drive the dashboard.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from .config import Config, ConfigError, write_problem
from .params import FILE_SHAPE

SAVE_SUFFIXES = (".yaml", ".yml")
MAX_PATH_FILE_BYTES = 5_000_000
SAVE_OFF_REMOTE = "off: the dashboard is exposed beyond this machine (--allow-remote)"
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


ORIGIN_REFUSED_CLOSE_CODE = 1008  # WebSocket close code "policy violation"
_DEFAULT_PORTS = {"http": 80, "https": 443}


def _host_port(netloc: str, default_port: int) -> tuple[str, int] | None:
    """`(host, port)` of an authority `host[:port]` (host lower-cased, IPv6 without brackets);
    None when it is not one (user info, a path, a bad port, an empty host)."""
    if not netloc or any(c in netloc for c in "@/?#\\ \t,"):
        return None
    try:
        parts = urlsplit("//" + netloc)
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    return parts.hostname, default_port if port is None else port


def websocket_allowed(origin: str | None, host_header: str | None, loopback_only: bool) -> str | None:
    """None if a WebSocket handshake with these `Origin` and `Host` headers may connect; else the
    reason it is refused.

    A browser always sends `Origin`: it must be this dashboard's own page, i.e. its host:port equal
    to `Host`'s (ports default to the scheme's: http 80, https 443; names compare case-insensitively),
    and, when `loopback_only` (the server listens on loopback), `Host` must be a loopback name
    (`localhost`, 127.0.0.0/8, `[::1]`): a page of another site that had its name re-pointed at
    127.0.0.1 (DNS rebinding) is same-origin with itself, but carries its own name in `Host`.
    No `Origin` (a program, not a page: it could send any Origin) is allowed."""
    if origin is None:
        return None
    origin = origin.strip()
    if origin.lower() == "null":
        return "Origin null (a sandboxed or local-file page) is not the dashboard's page"
    try:
        parts = urlsplit(origin)
    except ValueError:
        parts = None
    scheme = parts.scheme.lower() if parts else ""
    plain = parts is not None and scheme in _DEFAULT_PORTS and not (parts.path or parts.query or parts.fragment)
    page = _host_port(parts.netloc, _DEFAULT_PORTS[scheme]) if plain else None
    if page is None:
        return f"Origin {origin[:80]!r} is not an http(s) page's origin (scheme://host[:port], nothing after it)"
    if host_header is None or not host_header.strip():
        return "the handshake has an Origin but no Host header"
    host = _host_port(host_header.strip(), _DEFAULT_PORTS[scheme])
    if host != page:
        return f"Origin {origin[:80]!r} is another site than this dashboard (Host {host_header.strip()[:80]!r})"
    if loopback_only and not is_loopback(host[0]):
        return (
            f"Host {host_header.strip()[:80]!r} is not a loopback name (localhost, 127.0.0.0/8, [::1]) and the "
            "dashboard listens on this machine only (a re-pointed name: DNS rebinding)"
        )
    return None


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
        try:
            for path in (target, target.with_name(target.name + ".bak")):  # the backup is written too
                if (path.is_symlink() or path.exists()) and not _inside(path, self.save_dir):
                    raise AccessError(f"{path.name!r} leads outside {self.save_dir}; allowed: {allowed}")
                if path.exists() and not path.is_file():
                    raise AccessError(f"{path.name!r} is not a file; allowed: {allowed}")
        except OSError:  # a name too long for the file system: said below
            pass
        problem = write_problem(target)  # and the temporary file the write begins with, whose name is longer
        if problem:
            shown = repr(name) if len(name) <= 60 else f"{name[:40]!r}…{name[-12:]!r}"
            raise AccessError(f"{shown} cannot be saved: {problem}")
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
