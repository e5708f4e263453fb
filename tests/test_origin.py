"""WebSockets from other sites are refused (cross-site WebSocket hijacking, DNS rebinding): the rule
`websocket_allowed`, and its enforcement on a real server, for Python clients and in Chromium."""

from __future__ import annotations

import functools
import http.server
import os
import socket
import struct
import tempfile
import threading

import pytest
import viser
from websockets.exceptions import ConnectionClosed
from websockets.frames import OP_BINARY, Frame
from websockets.sync.client import connect

from app.access import ORIGIN_REFUSED_CLOSE_CODE, websocket_allowed
from app.dashboard import refuse_foreign_websockets

from conftest import wait_until

PROTOCOL = [f"viser-v{viser.__version__}"]


# ---- the rule -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "origin, host, loopback_only",
    [
        (None, "127.0.0.1:8080", True),  # a program, not a page
        (None, None, True),
        ("http://127.0.0.1:8080", "127.0.0.1:8080", True),
        ("http://localhost:8080", "localhost:8080", True),
        ("HTTP://LocalHost:8080", "localhost:8080", True),  # case
        ("http://[::1]:8080", "[::1]:8080", True),  # IPv6
        ("http://127.0.0.2:8080", "127.0.0.2:8080", True),  # all of 127.0.0.0/8
        ("http://localhost", "localhost:80", True),  # default port on one side
        ("https://dash.example.com", "dash.example.com:443", False),
        ("http://192.168.1.5:8080", "192.168.1.5:8080", False),  # --allow-remote: same origin, any host
    ],
)
def test_the_dashboards_own_page_and_programs_are_allowed(origin, host, loopback_only):
    assert websocket_allowed(origin, host, loopback_only) is None


@pytest.mark.parametrize(
    "origin, host, loopback_only, reason",
    [
        ("http://localhost:9100", "127.0.0.1:8080", True, "another site"),  # the trial's page
        ("http://127.0.0.1:9100", "127.0.0.1:8080", True, "another site"),  # same host, other port
        ("http://evil.example", "127.0.0.1:8080", True, "another site"),
        ("http://evil.example", "127.0.0.1:8080", False, "another site"),  # --allow-remote too
        ("https://127.0.0.1", "127.0.0.1:8080", True, "another site"),  # https default 443 vs 8080
        ("http://[::1]:8080", "[::2]:8080", True, "another site"),
        ("http://evil.example:8080", "evil.example:8080", True, "DNS rebinding"),
        ("http://localhost.evil.example:8080", "localhost.evil.example:8080", True, "DNS rebinding"),
        ("http://192.168.1.5:8080", "192.168.1.5:8080", True, "not a loopback name"),
        ("null", "127.0.0.1:8080", True, "null"),
        ("NULL", "127.0.0.1:8080", False, "null"),
        ("http://127.0.0.1:8080", None, True, "no Host"),
        ("http://127.0.0.1:8080", "  ", True, "no Host"),
        ("file://", "127.0.0.1:8080", True, "not an http"),
        ("chrome-extension://abc", "127.0.0.1:8080", True, "not an http"),
        ("http://127.0.0.1:8080/x", "127.0.0.1:8080", True, "not an http"),
        ("http://127.0.0.1:99999", "127.0.0.1:99999", True, "not an http"),  # bad port
        ("http://evil@127.0.0.1:8080", "127.0.0.1:8080", True, "not an http"),  # user info
        ("http://127.0.0.1:8080, http://evil.example", "127.0.0.1:8080", True, "not an http"),  # two Origins
        ("http://127.0.0.1:8080", "127.0.0.1:8080, evil.example", True, "another site"),  # two Hosts
        ("", "127.0.0.1:8080", True, "not an http"),
    ],
)
def test_other_sites_and_rebound_names_are_refused_with_a_reason(origin, host, loopback_only, reason):
    refusal = websocket_allowed(origin, host, loopback_only)
    assert refusal is not None and reason in refusal


# ---- on a real server -----------------------------------------------------------------------


@pytest.fixture
def guarded():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    refuse_foreign_websockets(server)
    number = server.gui.add_number("probe", 1.0)
    yield server, number
    server.stop()


def messages_until_quiet(ws, quiet_s=1.0):
    """(messages received, the close frame or None if still open after `quiet_s` of silence)."""
    n = 0
    try:
        while True:
            ws.recv(timeout=quiet_s)
            n += 1
    except TimeoutError:
        return n, None
    except ConnectionClosed as closed:
        return n, closed.rcvd


@pytest.mark.parametrize("origin", ["http://evil.example", "http://localhost:9100", "null"])
def test_a_python_client_with_a_foreign_origin_is_closed_before_any_message(guarded, origin):
    server, _ = guarded
    url = f"ws://127.0.0.1:{server.get_port()}"
    with connect(url, subprotocols=PROTOCOL, additional_headers={"Origin": origin}) as ws:
        n, close = messages_until_quiet(ws, 10.0)
    assert n == 0
    assert close is not None and close.code == ORIGIN_REFUSED_CLOSE_CODE


@pytest.mark.parametrize("own", [True, False])
def test_a_client_with_the_dashboards_origin_or_none_gets_the_page(guarded, own):
    server, _ = guarded
    port = server.get_port()
    headers = {"Origin": f"http://127.0.0.1:{port}"} if own else None
    with connect(f"ws://127.0.0.1:{port}", subprotocols=PROTOCOL, additional_headers=headers) as ws:
        n, close = messages_until_quiet(ws)
    assert close is None and n >= 1


def raw_handshake(port: int, host: str, origin: str, then: bytes = b"") -> bytes:
    """Everything the server sends back to one WebSocket handshake with these `Host` and `Origin`
    headers, followed in the same TCP write by `then` (frames the client sends at once)."""
    request = (
        f"GET / HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        f"Sec-WebSocket-Protocol: {PROTOCOL[0]}\r\nOrigin: {origin}\r\n\r\n"
    ).encode()
    received = b""
    with socket.create_connection(("127.0.0.1", port), timeout=15) as sock:
        sock.sendall(request + then)
        sock.settimeout(2.0)
        try:
            while chunk := sock.recv(65536):
                received += chunk
        except TimeoutError:
            pass
    return received


def gui_update(handle, value: float) -> bytes:
    """The masked frame of the GUI message a browser sends when `handle` is set to `value`."""
    import msgspec.msgpack
    from viser import _messages

    message = _messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})
    payload = msgspec.msgpack.encode(message.as_serializable_dict())
    return Frame(OP_BINARY, payload).serialize(mask=True, extensions=[])


def test_a_rebound_name_is_refused_and_what_it_sent_before_the_close_is_dropped(guarded):
    server, number = guarded
    port = server.get_port()
    evil = f"evil.example:{port}"  # evil.example re-pointed at 127.0.0.1: same origin with itself
    reply = raw_handshake(port, evil, f"http://{evil}", then=gui_update(number, 99.0))
    head, _, frames = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 101")
    assert frames[:1] == b"\x88"  # the first (and only) frame is the close
    assert struct.unpack("!H", frames[2:4])[0] == ORIGIN_REFUSED_CLOSE_CODE
    wait_until(lambda: not server._websock_server._live_connections, message="the refused connection to end")
    assert number.value == 1.0  # its GUI message, sent before the close, was never applied
    # the same bytes from the dashboard's own origin do change it (the test above could fail)
    raw_handshake(port, f"127.0.0.1:{port}", f"http://127.0.0.1:{port}", then=gui_update(number, 99.0))
    wait_until(lambda: number.value == 99.0, message="the own page's update to arrive")


def test_a_server_bound_to_all_addresses_checks_only_the_origin():
    server = viser.ViserServer(host="0.0.0.0", port=0, verbose=False)
    try:
        refuse_foreign_websockets(server)
        port = server.get_port()
        evil = f"evil.example:{port}"
        own = raw_handshake(port, evil, f"http://{evil}")  # a name of this machine's, as far as we know
        assert own.startswith(b"HTTP/1.1 101") and own.partition(b"\r\n\r\n")[2][:1] != b"\x88"
        foreign = raw_handshake(port, f"127.0.0.1:{port}", "http://evil.example").partition(b"\r\n\r\n")[2]
        assert foreign[:1] == b"\x88"
    finally:
        server.stop()


# ---- in Chromium ----------------------------------------------------------------------------

OPEN_SOCKET = """(url) => new Promise(resolve => {
    const ws = new WebSocket(url, [PROTOCOL]);
    ws.binaryType = 'arraybuffer';
    let messages = 0;
    ws.onmessage = () => { messages++; };
    ws.onclose = (e) => resolve({closed: true, code: e.code, messages});
    setTimeout(() => resolve({closed: false, state: ws.readyState, messages}), 20000);
})""".replace("PROTOCOL", repr(PROTOCOL[0]))


def test_a_page_of_another_site_in_the_same_browser_cannot_reach_the_dashboard(capfd):
    from test_browser import CHROMIUM, CHROMIUM_ARGS

    if not os.path.exists(CHROMIUM):
        if os.environ.get("CI"):
            pytest.fail("Debian's chromium is not installed")
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server)
    port = server.get_port()
    with tempfile.TemporaryDirectory() as site, tempfile.TemporaryDirectory() as profile:
        with open(os.path.join(site, "index.html"), "w") as f:
            f.write("<html><body>another site</body></html>")
        handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=site)
        handler.log_message = lambda *a: None
        other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=other.serve_forever, daemon=True).start()
        try:
            assert dash.wait_idle(60)
            with sync_playwright() as pw:
                context = pw.chromium.launch_persistent_context(
                    profile,
                    executable_path=CHROMIUM,
                    headless=True,
                    args=[*CHROMIUM_ARGS, "--host-resolver-rules=MAP evil.example 127.0.0.1"],
                    viewport={"width": 640, "height": 400},
                )
                own = context.new_page()
                own.goto(f"http://127.0.0.1:{port}")
                own.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
                wait_until(lambda: len(server.get_clients()) == 1, message="the dashboard's page to connect")

                foreign = context.new_page()
                foreign.goto(f"http://127.0.0.1:{other.server_address[1]}/")
                result = foreign.evaluate(OPEN_SOCKET, f"ws://127.0.0.1:{port}")
                assert result == {"closed": True, "code": ORIGIN_REFUSED_CLOSE_CODE, "messages": 0}
                foreign.close()

                rebound = context.new_page()  # the dashboard's own page, under a re-pointed name
                rebound.goto(f"http://evil.example:{port}/")
                result = rebound.evaluate(OPEN_SOCKET, f"ws://evil.example:{port}")
                assert result == {"closed": True, "code": ORIGIN_REFUSED_CLOSE_CODE, "messages": 0}
                # its viser client keeps reconnecting (each socket opens, then is closed at once: "Connected"
                # may flash), and none of the dashboard's panels reaches it, while the own page has them
                rebound.wait_for_timeout(2000)
                assert "Playback" not in rebound.locator("body").inner_text()
                assert "Playback" in own.locator("body").inner_text()
                rebound.close()

                # the dashboard's own page was not disturbed: still one client, and it still gets updates
                assert len(server.get_clients()) == 1
                server.gui.add_markdown("origin-probe-after-refusals")
                own.wait_for_function(
                    "() => document.body.innerText.includes('origin-probe-after-refusals')", timeout=30_000
                )
                context.close()
        finally:
            other.shutdown()
            other.server_close()
            dash.close()
            server.stop()
    err = capfd.readouterr().err
    assert "refused a WebSocket connection" in err
    assert "Traceback" not in err and "Error" not in err
