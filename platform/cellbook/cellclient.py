"""``CellClient``: the cell service's HTTP/JSON API from a user's machine (standard library only, so the
``ablations cell`` commands start fast and need neither Ray nor MLflow)."""

from __future__ import annotations

import json
import urllib.error
import urllib.parse
import urllib.request
from datetime import datetime
from typing import Any

USER_HEADER = "X-Cell-User"


class CellServiceError(Exception):
    """A request the service refused: HTTP ``status``, short ``reason``, the message in words, and the
    ``field`` (body field, query parameter or header) it refused, where one is to blame."""

    def __init__(self, status: int, reason: str, message: str, *, field: str | None = None) -> None:
        self.status, self.reason, self.message, self.field = status, reason, message, field
        super().__init__(f"{reason}: {message}")


class CellClient:
    """``CellClient(url, user=..., token=...)``: one method per request; refusals raise ``CellServiceError``."""

    def __init__(self, url: str, *, user: str, token: str | None = None, timeout_s: float = 30.0) -> None:
        self.url, self.user, self.token, self.timeout_s = url.rstrip("/"), user, token, timeout_s

    def request(
        self, method: str, path: str, body: dict[str, Any] | None = None, query: dict[str, str] | None = None
    ) -> Any:
        url = self.url + path + (("?" + urllib.parse.urlencode(query)) if query else "")
        data = json.dumps(body).encode() if body is not None else None
        headers = {USER_HEADER: self.user, "Content-Type": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as e:
            try:
                payload = json.loads(e.read())
            except ValueError:
                payload = {"error": "http", "message": str(e)}
            raise CellServiceError(
                e.code, payload.get("error", "http"), payload.get("message", ""), field=payload.get("field")
            ) from None
        except urllib.error.URLError as e:
            raise CellServiceError(0, "unreachable", f"no cell service at {self.url} ({e.reason})") from None

    def status(self) -> Any:
        return self.request("GET", "/status")

    def windows(self) -> Any:
        return self.request("GET", "/windows")

    def open_window(self, *, start: datetime, end: datetime, note: str = "") -> Any:
        return self.request("POST", "/windows", {"start": start.isoformat(), "end": end.isoformat(), "note": note})

    def bookings(self, *, owner: str | None = None, states: list[str] | None = None) -> Any:
        query = {k: v for k, v in (("owner", owner), ("states", ",".join(states) if states else None)) if v}
        return self.request("GET", "/bookings", query=query)

    def book(
        self,
        *,
        study: str,
        models: list[str],
        start: datetime,
        length_s: float,
        budget: dict[str, int] | None = None,
        picks: int | None = None,
        epochs: int | None = None,
        note: str = "",
        new_job: bool = False,
        job_id: str | None = None,
    ) -> Any:
        """``budget``: the job's, in its study step's names; ``picks``/``epochs`` are shorthand for its entries."""
        body = {
            "study": study,
            "models": models,
            "start": start.isoformat(),
            "length_s": length_s,
            "budget": budget,
            "picks": picks,
            "epochs": epochs,
            "note": note,
            "new_job": new_job,
            "job_id": job_id,
        }
        return self.request("POST", "/bookings", body)

    def cancel(self, booking_id: int, *, reason: str = "") -> Any:
        return self.request("POST", f"/bookings/{booking_id}/cancel", {"reason": reason})

    def job(self, job_id: str) -> Any:
        return self.request("GET", f"/jobs/{job_id}")

    def grant_operator(self, name: str) -> Any:
        return self.request("POST", "/operators", {"name": name})

    def clear_fault(self) -> Any:
        return self.request("POST", "/fault/clear", {})
