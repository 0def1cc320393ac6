"""The cell service under hostile or careless clients, over real sockets: half-open connections, bad
Content-Length, oversized bodies and text fields, values that do not fit (NaN, 1e300, 10^30, year 9999,
deep JSON), and Host headers of other names (DNS rebinding). Real service, real Ray actor, real MLflow."""

import http.client
import json
import selectors
import socket
import threading
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from cellbook.cellclient import CellClient
from cellbook.cellconfig import CellServiceConfig
from cellbook.cellservice import CellService

from tests.cell_rigs import log_model_runs, train_tiny_models

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "experiments" / "real_eval.yaml"
REQUEST_TIMEOUT_S = 5.0  # the service's default: a request's head and body must arrive within it


@pytest.fixture(scope="module")
def service(tmp_path_factory, mlflow_server, ray_session):
    root = tmp_path_factory.mktemp("cell-limits")
    runs = log_model_runs(mlflow_server, train_tiny_models(root / "models"))
    # resource=None: this module's cell needs no robot_cell node, so it never competes with other modules'
    config = CellServiceConfig(
        book=root / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        studies=[STUDY],
        port=0,
        actor_name=f"cell-{uuid.uuid4().hex[:6]}",
        resource=None,
        min_slot_s=1,
        operators=["olga"],
    )
    with CellService(config, tracking_uri=mlflow_server, runs_root=root / "runs") as svc:
        now = datetime.now(UTC)
        CellClient(svc.url, user="olga").open_window(start=now, end=now + timedelta(days=2))
        yield svc, [f"teacher={runs['teacher']}", f"student={runs['student']}"]


def _port(svc: CellService) -> int:
    return int(urlsplit(svc.url).port)


def send(
    port: int,
    method: str,
    path: str,
    body: bytes | None = None,
    *,
    host: str | None = None,
    user: str = "ann",
    headers: dict[str, str] | None = None,
    timeout_s: float = 15.0,
) -> tuple[int, dict]:
    """One request by http.client with the Host header chosen by the test; (status, JSON payload)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
        conn.putheader("X-Cell-User", user)
        for k, v in (headers or {}).items():
            conn.putheader(k, v)
        if body is not None and "Content-Length" not in (headers or {}):
            conn.putheader("Content-Length", str(len(body)))
        conn.endheaders(body)
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read() or b"{}")
    finally:
        conn.close()


def raw_exchange(port: int, data: bytes, *, timeout_s: float = 15.0) -> tuple[int, dict]:
    """Send ``data`` as is on a fresh connection and read the answer until the service closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(data)
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
    head, _, body = b"".join(chunks).partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body or b"{}")


def wait_closed(socks: list[socket.socket], *, timeout_s: float) -> dict[socket.socket, float]:
    """When (monotonic) the service closed each socket (EOF or reset), reading whatever it said first."""
    sel = selectors.DefaultSelector()
    for s in socks:
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
    closed: dict[socket.socket, float] = {}
    deadline = time.monotonic() + timeout_s
    while len(closed) < len(socks) and time.monotonic() < deadline:
        for key, _ in sel.select(timeout=0.2):
            try:
                data = key.fileobj.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                closed[key.fileobj] = time.monotonic()
                sel.unregister(key.fileobj)
    sel.close()
    return closed


def test_half_open_connections_are_dropped_and_hold_no_handler_thread(service):
    svc, _ = service
    port = _port(svc)
    head = f"POST /windows HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Cell-User: olga\r\n".encode()
    before = threading.active_count()
    t0 = time.monotonic()
    stalled = [socket.create_connection(("127.0.0.1", port)) for _ in range(80)]  # half a head, then silence
    for s in stalled:
        s.sendall(head)
    bodiless = [socket.create_connection(("127.0.0.1", port)) for _ in range(60)]  # a head, never the body
    for s in bodiless:
        s.sendall(head + b"Content-Length: 100\r\n\r\n")
    dripping = [socket.create_connection(("127.0.0.1", port)) for _ in range(60)]  # a byte of head at a time
    stop = threading.Event()

    def drip() -> None:
        for s in dripping:
            s.sendall(head)
        while not stop.wait(0.2):
            for s in dripping:
                try:
                    s.send(b"X")
                except OSError:
                    pass

    dripper = threading.Thread(target=drip, daemon=True)
    dripper.start()
    try:
        time.sleep(1.0)
        held_threads = threading.active_count() - before - 1  # less the dripper
        t = time.monotonic()
        assert isinstance(CellClient(svc.url, user="ann").windows(), list)
        answered_s = time.monotonic() - t
        closed = wait_closed(stalled + bodiless + dripping, timeout_s=REQUEST_TIMEOUT_S + 15)
    finally:
        stop.set()
        dripper.join()
        for s in stalled + bodiless + dripping:
            s.close()
    print(
        f"200 half-open: {held_threads} threads held, normal client answered in {answered_s:.2f}s, "
        f"{len(closed)} closed, last after {max(closed.values(), default=t0) - t0:.1f}s"
    )
    assert held_threads <= 2, f"{held_threads} threads held by 200 half-open connections"
    assert answered_s < 3.0
    assert len(closed) == 200, f"{200 - len(closed)} half-open connections still open"
    assert max(closed.values()) - t0 < REQUEST_TIMEOUT_S + 10
    assert isinstance(CellClient(svc.url, user="ann").windows(), list)  # and it still serves


def test_bad_content_lengths_and_oversized_bodies_are_refused_at_once(service):
    svc, _ = service
    port = _port(svc)
    head = f"POST /windows HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Cell-User: olga\r\n"
    t = time.monotonic()
    status, payload = raw_exchange(port, (head + "Content-Length: -1\r\n\r\n{}").encode())
    assert status == 400 and payload["field"] == "Content-Length" and "-1" in payload["message"]
    status, payload = raw_exchange(port, (head + "Content-Length: 10000000\r\n\r\n").encode() + b"{" * 1000)
    assert status == 413 and payload["field"] == "Content-Length" and "65536" in payload["message"]
    status, payload = raw_exchange(port, (head + "Transfer-Encoding: chunked\r\n\r\n5\r\n{}{}{\r\n").encode())
    assert status == 411 and payload["field"] == "Transfer-Encoding"
    assert time.monotonic() - t < REQUEST_TIMEOUT_S  # answered, not left to time out
    # a whole body too big, as a client sends it: refused with the reason, not a reset connection
    note = json.dumps({"start": "2030-05-06T08:00:00+00:00", "end": "2030-05-06T09:00:00+00:00", "note": "x" * 500_000})
    status, payload = send(port, "POST", "/windows", note.encode(), user="olga")
    assert status == 413 and "65536" in payload["message"]


def _book_bytes(svc: CellService) -> int:
    return sum(p.stat().st_size for p in svc.config.book.parent.glob(svc.config.book.name + "*"))


def test_oversized_text_fields_are_refused_naming_the_field_and_the_limit(service):
    svc, models = service
    port = _port(svc)
    olga, ann = CellClient(svc.url, user="olga"), CellClient(svc.url, user="ann")
    start = datetime.now(UTC) + timedelta(hours=1)
    grown = _book_bytes(svc)
    for i in range(4):  # the probe's cycles: each wrote a 10 MB note and reason into the book
        at = start + timedelta(minutes=10 * i)
        status, payload = send(
            port,
            "POST",
            "/bookings",
            json.dumps(
                {
                    "study": "real_eval",
                    "models": models,
                    "start": at.isoformat(),
                    "length_s": 60,
                    "picks": 5,
                    "note": "n" * 60_000,
                }
            ).encode(),
        )
        assert (status, payload["field"]) == (400, "note") and "at most 1000 characters" in payload["message"]
        b = ann.book(study="real_eval", models=models, start=at, length_s=60, picks=5, note="fine", new_job=True)
        status, payload = send(
            port, "POST", f"/bookings/{b['id']}/cancel", json.dumps({"reason": "r" * 60_000}).encode()
        )
        assert (status, payload["field"]) == (400, "reason") and "at most 1000 characters" in payload["message"]
        assert ann.cancel(b["id"], reason="r" * 1000)["state"] == "cancelled"
    assert _book_bytes(svc) - grown < 200_000, "the slot book grew by the refused texts"
    status, payload = send(
        port,
        "POST",
        "/windows",
        json.dumps(
            {"start": start.isoformat(), "end": (start + timedelta(hours=1)).isoformat(), "note": "w" * 1001}
        ).encode(),
        user="olga",
    )
    assert (status, payload["field"]) == (400, "note")
    status, payload = send(port, "POST", "/operators", json.dumps({"name": "o" * 201}).encode(), user="olga")
    assert (status, payload["field"]) == (400, "name") and "at most 200 characters" in payload["message"]
    status, payload = send(port, "GET", "/windows", user="u" * 201)
    assert (status, payload["field"]) == (400, "X-Cell-User") and "at most 200 characters" in payload["message"]
    status, payload = send(port, "GET", "/bookings?owner=" + "o" * 201)
    assert (status, payload["field"]) == (400, "owner")
    assert olga.windows()  # nothing above broke the service


def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("length_s", "NaN", "finite"),
        ("length_s", "Infinity", "finite"),
        ("length_s", "-Infinity", "finite"),
        ("length_s", "1e300", "at most 31622400"),
        ("length_s", "1e400", "finite"),
        ("picks", str(10**30), "at most 10000000"),
        ("picks", "true", "whole number"),
        ("picks", "2.5", "whole number"),
        ("epochs", str(-(10**30)), "at least 1"),
        ("budget", '{"picks": 0}', "budget.picks=0"),
        ("budget", '{"picks": 2.5}', "whole number"),
        ("budget", "{}", "an object of 1 to 16"),
        ("start", '"9999-12-31T22:00:00+00:00"', "2200-01-01"),
        ("start", '"0001-01-01T00:00:00+00:00"', "2000-01-01"),
        ("start", '"2030-05-06T08:00:00"', "zone"),
        ("models", json.dumps([f"m{i}" for i in range(1000)]), "at most 16"),
        ("models", _deep(5000), "nests deeper than"),
        ("note", '"\\ud800"', "not valid JSON"),  # a lone surrogate: no text SQLite can store
        ("study", '"' + "s" * 300 + '"', "at most 200 characters"),
        ("colour", '"red"', "allowed fields"),
    ],
)
def test_invalid_booking_values_answer_400_naming_the_field(service, field, value, allowed):
    svc, models = service
    body = {
        "study": "real_eval",
        "models": models,
        "start": (datetime.now(UTC) + timedelta(hours=30)).isoformat(),
        "length_s": 60,
        "picks": 5,
    }
    text = json.dumps({**body, field: "@@"}).replace('"@@"', value)  # the value as raw JSON text
    status, payload = send(_port(svc), "POST", "/bookings", text.encode())
    assert status == 400, payload
    assert payload["field"] == field and field in payload["message"] and allowed in payload["message"], payload


def test_a_budget_the_study_step_does_not_declare_is_refused_naming_it(service):
    """The budget is the step's own: its entries must be parameters the study's step takes and the study
    leaves unset (real_eval's evaluate_on_cell: picks, epochs), or the booking is refused (409) naming it."""
    svc, models = service
    body = {
        "study": "real_eval",
        "models": models,
        "start": (datetime.now(UTC) + timedelta(hours=30)).isoformat(),
        "length_s": 60,
        "budget": {"spins": 3},
    }
    status, payload = send(_port(svc), "POST", "/bookings", json.dumps(body).encode())
    assert (status, payload["error"]) == (409, "bad_quantity"), payload
    assert "budget.spins=3" in payload["message"] and "it takes picks, epochs" in payload["message"], payload
    body["budget"] = {"record": 1}  # a parameter the study sets is no budget
    status, payload = send(_port(svc), "POST", "/bookings", json.dumps(body).encode())
    assert status == 409 and "budget.record=1" in payload["message"], payload


def test_values_out_of_range_elsewhere_answer_4xx_naming_them(service):
    svc, _ = service
    port = _port(svc)
    window = {"start": "2030-05-06T08:00:00+00:00", "end": "9999-12-31T23:59:00+00:00"}
    status, payload = send(port, "POST", "/windows", json.dumps(window).encode(), user="olga")
    assert (status, payload["field"]) == (400, "end") and "2200-01-01" in payload["message"]
    status, payload = send(port, "POST", f"/bookings/{10**30}/cancel", b"{}")
    assert (status, payload["field"]) == (400, "booking id")
    status, payload = send(port, "POST", "/bookings/1/change", json.dumps({"picks": 10**30}).encode())
    assert (status, payload["field"]) == (400, "picks")
    status, payload = send(port, "POST", "/windows", _deep(100_000).encode(), user="olga")  # past the body limit
    assert status == 413 and payload["field"] == "Content-Length"
    status, payload = send(
        port,
        "POST",
        "/windows",
        b'{"start": "2030-05-06T08:00:00+00:00", "end": ' + _deep(900).encode() + b"}",
        user="olga",
    )
    assert (status, payload["field"]) == (400, "end") and "nests deeper than" in payload["message"]
    status, payload = send(port, "POST", "/windows", b"[1, 2]", user="olga")
    assert status == 400 and "a JSON object" in payload["message"]
    status, payload = send(port, "GET", "/bookings?states=booked,lost")
    assert (status, payload["field"]) == (400, "states") and 'states[1]="lost"' in payload["message"]


@pytest.mark.parametrize("host", ["evil.example:{port}", "127.0.0.1:{other}", "localhost", "10.0.0.1:{port}", ""])
def test_a_host_header_of_another_name_is_refused_on_loopback(service, host):
    svc, _ = service
    port = _port(svc)
    status, payload = send(port, "GET", "/windows", host=host.format(port=port, other=port + 1))
    assert status == 421 and payload["field"] == "Host", payload
    assert f"127.0.0.1:{port}" in payload["message"] and f"localhost:{port}" in payload["message"]


def test_loopback_names_with_the_port_are_accepted_and_a_missing_host_is_refused(service):
    svc, _ = service
    port = _port(svc)
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LocalHost:{port}", f"[::1]:{port}"):
        assert send(port, "GET", "/windows", host=host)[0] == 200, host
    status, payload = raw_exchange(port, b"GET /windows HTTP/1.0\r\nX-Cell-User: ann\r\n\r\n")
    assert status == 421 and payload["field"] == "Host"
