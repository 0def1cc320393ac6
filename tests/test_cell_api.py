"""The cell service's API as FastAPI serves it: the OpenAPI document lists every endpoint with its request
schema (the pydantic models that check the requests), malformed requests answer 400 naming the field in the
JSON shape the CLI client and the page read, and the API page draws the document in headless Chromium.
Real service on uvicorn, real Ray actor, real MLflow (the session fixtures)."""

import http.client
import json
import socket
import uuid
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from cellbook.cellclient import CellClient, CellServiceError
from cellbook.cellconfig import CellServiceConfig
from cellbook.cellservice import CellService
from cellbook.slots import MAX_ID, MAX_TEXT

from tests.cdp import Browser

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "experiments" / "real_eval.yaml"
ENDPOINTS = {
    ("/status", "get"),
    ("/me", "get"),
    ("/calendar.ics", "get"),
    ("/windows", "get"),
    ("/windows", "post"),
    ("/bookings", "get"),
    ("/bookings", "post"),
    ("/bookings/{booking_id}/cancel", "post"),
    ("/bookings/{booking_id}/change", "post"),
    ("/jobs/{job_id}", "get"),
    ("/operators", "post"),
    ("/fault/clear", "post"),
}


@pytest.fixture(scope="module")
def service(tmp_path_factory, mlflow_server, ray_session):
    root = tmp_path_factory.mktemp("cell-api")
    config = CellServiceConfig(
        book=root / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        studies=[STUDY],
        port=0,
        actor_name=f"cell-{uuid.uuid4().hex[:6]}",
        resource=None,
        operators=["olga"],
    )
    with CellService(config, tracking_uri=mlflow_server, runs_root=root / "runs") as svc:
        yield svc


def get(url: str, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection(urlsplit(url).hostname, urlsplit(url).port, timeout=15)
    try:
        conn.request("GET", path, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def test_openapi_lists_every_endpoint_with_its_request_schema(service):
    status, headers, data = get(service.url, "/openapi.json")  # no identity needed: it describes, holds no data
    assert status == 200 and headers["content-type"] == "application/json"
    doc = json.loads(data)
    listed = {(path, method) for path, ops in doc["paths"].items() for method in ops}
    assert listed == ENDPOINTS, listed ^ ENDPOINTS
    schemas = doc["components"]["schemas"]
    for path, model in (
        ("/bookings", "BookRequest"),
        ("/windows", "WindowRequest"),
        ("/operators", "OperatorRequest"),
        ("/bookings/{booking_id}/cancel", "CancelRequest"),
        ("/bookings/{booking_id}/change", "ChangeRequest"),
    ):
        body = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": f"#/components/schemas/{model}"} and model in schemas
    book = schemas["BookRequest"]
    assert set(book["required"]) == {"study", "models", "start", "length_s"} and book["additionalProperties"] is False
    assert book["properties"]["note"]["maxLength"] == MAX_TEXT and book["properties"]["models"]["maxItems"] == 16
    assert book["properties"]["start"]["format"] == "date-time"
    assert "finite" in book["properties"]["length_s"]["description"]
    (param,) = doc["paths"]["/bookings/{booking_id}/cancel"]["post"]["parameters"]
    assert param["name"] == "booking_id" and param["schema"]["maximum"] == MAX_ID
    # refusals are documented as the service answers them (400 and the rest), never FastAPI's 422
    for ops in doc["paths"].values():
        for op in ops.values():
            assert "422" not in op["responses"] and op["responses"]["4XX"]["content"]
    assert set(schemas["Refusal"]["properties"]) == {"error", "message", "field"}


def test_malformed_requests_answer_400_naming_the_field(service):
    ann = CellClient(service.url, user="ann")

    def refused(method: str, path: str, body=None) -> CellServiceError:
        with pytest.raises(CellServiceError) as info:
            ann.request(method, path, body)
        return info.value

    e = refused("POST", "/bookings", {"study": "real_eval", "models": ["m"], "length_s": 60})
    assert (e.status, e.field) == (400, "start") and "required" in e.message and "ISO 8601" in e.message
    e = refused(
        "POST", "/bookings", {"study": "real_eval", "models": "m", "start": "2030-05-06T08:00:00+00:00", "length_s": 60}
    )
    assert (e.status, e.field) == (400, "models") and "list" in e.message
    e = refused("POST", "/bookings/abc/cancel", {})
    assert (e.status, e.field) == (400, "booking id") and f"from 1 to {MAX_ID}" in e.message
    e = refused("GET", "/jobs/" + "j" * 201)
    assert (e.status, e.field) == (400, "job id")
    e = refused("POST", "/fault/clear", {"all": True})
    assert (e.status, e.field) == (400, "all") and "allowed fields" in e.message
    e = refused("GET", "/nowhere")
    assert (e.status, e.reason) == (404, "not_found") and "GET /nowhere" in e.message
    port = urlsplit(service.url).port
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=15)
    try:  # not JSON: the field whose value broke it
        conn.request("POST", "/operators", body=b'{"name": "bo', headers={"X-Cell-User": "olga"})
        resp = conn.getresponse()
        payload = json.loads(resp.read())
    finally:
        conn.close()
    assert (resp.status, payload["field"]) == (400, "name") and "not valid JSON" in payload["message"]
    with socket.create_connection(("127.0.0.1", port), timeout=15) as s:  # h11 refuses it: JSON all the same
        s.sendall(b"NOT HTTP AT ALL\r\n\r\n")
        answer = b"".join(iter(lambda: s.recv(65536), b""))
    head, _, data = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") and json.loads(data)["error"] == "bad_request"


def test_the_api_page_draws_every_endpoint_in_chromium(service):
    status, headers, page = get(service.url, "/docs")
    assert status == 200 and headers["content-type"].startswith("text/html") and b'src="/docs.js"' in page
    # its own script only: no CDN, so the calendar page's CSP holds for it too
    assert "script-src 'self'" in headers["content-security-policy"] and headers["x-frame-options"] == "DENY"
    with Browser() as browser:
        tab = browser.open(service.url + "/docs")
        tab.wait_for("document.body.dataset.state === 'ready'", what="the API page")
        drawn = tab.evaluate(
            "JSON.stringify([...document.querySelectorAll('section')].map("
            "(s) => [s.dataset.path, s.dataset.method.toLowerCase()]))"
        )
        assert {tuple(x) for x in json.loads(drawn)} == ENDPOINTS
        book = tab.evaluate("document.querySelector('section[data-path=\"/bookings\"][data-method=POST]').innerText")
    assert "note" in book and f"a text of at most {MAX_TEXT} characters" in book and "length_s (required)" in book
