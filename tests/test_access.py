"""The browser's reach into the server's files (issue 17): Save stays in one folder, path files
are read from one folder, and a dashboard reachable from other machines takes consent."""

from __future__ import annotations

import os
import subprocess
import time

import pytest
import yaml

from app.access import AccessError, FileAccess, is_loopback
from app.config import Config, dump_yaml

from conftest import reap, tracktune_command


@pytest.fixture
def folders(tmp_path):
    save, outside = tmp_path / "save", tmp_path / "outside"
    save.mkdir()
    outside.mkdir()
    return save, outside


@pytest.mark.parametrize(
    "name",
    ["/etc/cron.d/x.yaml", "../x.yaml", "a/b.yaml", "a\\b.yaml", ".bashrc.yaml", "x.txt", "x", "", "..", "x.yaml\0"],
)
def test_save_refuses_anything_but_a_plain_yaml_name_in_the_save_folder(folders, name):
    save, _ = folders
    with pytest.raises(AccessError, match="plain file name|does not end"):
        FileAccess.local(save).save_target(name)


def test_save_refuses_a_symlink_that_leads_outside(folders):
    save, outside = folders
    (outside / "victim.yaml").write_text("precious\n")
    (save / "link.yaml").symlink_to(outside / "victim.yaml")
    (save / "other.yaml.bak").symlink_to(outside / "victim.yaml")  # the backup would be written through it
    access = FileAccess.local(save)
    for name in ("link.yaml", "other.yaml"):
        with pytest.raises(AccessError, match="leads outside"):
            access.save_target(name)
    assert (outside / "victim.yaml").read_text() == "precious\n"


def test_remote_access_has_no_save_and_no_server_paths(folders):
    access = FileAccess.remote()
    with pytest.raises(AccessError, match="off"):
        access.save_target("x.yaml")
    config = Config({"path.shape": "file", "path.file": "w.csv"})
    with pytest.raises(Exception, match="path.file: server paths are off"):
        access.inline_path(config)


@pytest.mark.parametrize(
    "host, loopback",
    [("127.0.0.1", True), ("127.0.0.2", True), ("localhost", True), ("::1", True), ("[::1]", True),
     ("0.0.0.0", False), ("::", False), ("192.168.1.5", False), ("example.org", False)],
)
def test_loopback_hosts(host, loopback):
    assert is_loopback(host) == loopback


@pytest.fixture
def served(folders):
    """A dashboard on a real viser server whose browser may save into and read from `save`."""
    import viser

    from app.dashboard import Dashboard

    save, outside = folders
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, access=FileAccess.local(save))
    assert dash.wait_idle(60)
    yield dash, save, outside
    dash.close()
    server.stop()


def test_dashboard_save_writes_only_inside_the_save_folder_keeping_a_backup(served):
    dash, save, outside = served
    for name in (str(outside / "x.yaml"), "../x.yaml", "a/b.yaml"):
        dash.save_path.value = name
        dash._on_save()
        assert "Not saved" in dash.status.content and str(save) in dash.status.content, dash.status.content
    assert list(outside.iterdir()) == []
    (save / "link.yaml").symlink_to(outside / "victim.yaml")
    dash.save_path.value = "link.yaml"
    dash._on_save()
    assert "leads outside" in dash.status.content and not (outside / "victim.yaml").exists()
    dash.save_path.value = "tuned.yaml"
    dash._on_save()
    assert "Saved" in dash.status.content and Config.from_nested(yaml.safe_load((save / "tuned.yaml").read_text()))
    dash._on_save()
    assert (save / "tuned.yaml.bak").is_file() and "previous version kept" in dash.status.content
    # trial: a 300-character name raised in the server (File name too long) and the status kept "Saved ..."
    before = sorted(save.iterdir())
    for length in (300, 250):  # its own stat fails; its temporary file's and backup's names are too long
        dash.save_path.value = "a" * (length - 5) + ".yaml"
        dash._on_save()
        status = dash.status.content
        assert "Not saved" in status and f"has {length} bytes; at most 241 fit here" in status, status
    assert sorted(save.iterdir()) == before


def test_an_uploaded_config_naming_a_server_file_outside_the_data_folder_is_refused(served):
    dash, save, outside = served
    solution = dash.solution
    secret = outside / "secret.csv"
    secret.write_text("0,0\n1,1\n2,0\n3,1\n")  # a readable, valid waypoint file: it must still not be read
    for target in ("/etc/passwd", str(secret), "../outside/secret.csv"):
        doc = Config().nested()
        doc["path"].update({"shape": "file", "file": target, "waypoints": None})

        class Upload:
            name, content = "evil.yaml", yaml.safe_dump(doc).encode()

        dash.upload._impl.value = Upload()  # what a browser upload sets before the callback runs
        dash._on_upload(None)
        assert "Not applied" in dash.status.content and "only files inside" in dash.status.content
        assert "root:" not in dash.status.content
        assert dash.config["path.shape"] == "bell" and dash.solution is solution


def test_a_path_file_inside_the_data_folder_is_read_once_and_kept_inline(served):
    dash, save, _ = served
    (save / "w.csv").write_text("x,y\n0,0\n1,0\n2,1\n3,1\n4,1\n5,0\n")
    dash.controls["path.file"].main.value = "w.csv"
    dash.controls["path.shape"].main.value = "file"
    assert dash.wait_idle(30)
    assert dash.config["path.points"][-1] == (5.0, 0.0)
    (save / "w.csv").unlink()  # nothing reads it again: the export is self-contained
    exported = Config.from_nested(yaml.safe_load(dash.export_text()))
    assert exported["path.points"] == dash.config["path.points"]


def test_serve_on_a_non_loopback_host_without_consent_exits_2_at_once():
    proc = subprocess.run(
        tracktune_command("serve", "--host", "0.0.0.0", "--port", "0"), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2, proc.stderr
    assert "--host" in proc.stderr and "--allow-remote" in proc.stderr and "ssh -L" in proc.stderr
    assert "Traceback" not in proc.stderr and "tracktune dashboard:" not in proc.stdout  # no server started


@pytest.mark.parametrize(
    "args, field, says",
    [
        (("--port", "99999"), "--port", "allowed: [0, 65535]"),
        (("--port", "-5"), "--port", "allowed: [0, 65535]"),
        (("--host", "192.0.2.1", "--allow-remote"), "--host", "cannot listen on '192.0.2.1'"),  # not this machine's
        (("--host", "no-such-host.invalid", "--allow-remote"), "--host", "cannot listen on"),
    ],
)
def test_serve_where_it_cannot_listen_exits_2_at_once(args, field, says):
    """The server's own thread would fail to bind and leave a process that ignores SIGTERM."""
    proc = subprocess.run(tracktune_command("serve", *args), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"tracktune: {field}: " in proc.stderr and says in proc.stderr
    assert "Traceback" not in proc.stderr and "tracktune dashboard:" not in proc.stdout


def test_serve_with_a_missing_save_dir_exits_2(tmp_path):
    proc = subprocess.run(
        tracktune_command("serve", "--port", "0", "--save-dir", str(tmp_path / "nope")), capture_output=True, text=True
    )
    assert proc.returncode == 2 and "--save-dir" in proc.stderr


def test_serve_with_consent_warns_and_turns_save_off(tmp_path):
    import re
    import signal
    import socket
    import urllib.request

    proc = subprocess.Popen(
        tracktune_command("serve", "--host", "0.0.0.0", "--port", "0", "--allow-remote"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        lines = []
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and "no authentication" not in "".join(lines):
            lines.append(proc.stdout.readline())  # viser prints its own banner for 0.0.0.0 first
        text = "".join(lines)
        assert "no authentication" in text and "Save and server file paths are off" in text, text
        line = next(x for x in lines if "tracktune dashboard:" in x)
        assert "0.0.0.0" not in line and f"http://{socket.gethostname()}:" in line, line  # a URL one can open
        port = re.search(r":(\d+)", line.split("tracktune dashboard:")[1]).group(1)
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30).read().decode()  # loopback only
        assert "<html" in page.lower()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        reap(proc)
    assert list(tmp_path.iterdir()) == []


def test_remote_dashboard_refuses_save(tmp_path):
    import viser

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, access=FileAccess.remote())
    try:
        assert dash.wait_idle(60)
        dash.save_path.value = "x.yaml"
        dash._on_save()
        assert "saving on the server is off" in dash.status.content
        assert dash.save.disabled and "exposed beyond this machine (--allow-remote)" in dash.save_off.content
        assert dump_yaml(dash.config)  # the download path still works
    finally:
        dash.close()
        server.stop()
