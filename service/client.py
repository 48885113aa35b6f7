"""The Python client of the pointmill service.

>>> from service.client import Client
>>> c = Client("http://127.0.0.1:8000", token)            # doctest: +SKIP
>>> job = c.submit("jobs/city.toml")                       # doctest: +SKIP
>>> job.wait(progress=True).state                          # doctest: +SKIP
'succeeded'

Errors from the API become typed exceptions carrying the server's message (and, for an
invalid spec, every bad field): :class:`SpecRejected` (422), :class:`Unauthorized` (401),
:class:`Forbidden` (403), :class:`NotFound` (404), :class:`Conflict` (409),
:class:`PayloadTooLarge` (413), :class:`ServerError` (5xx).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from pointmill.catalog.errors import PointmillError

TERMINAL = ("succeeded", "succeeded_with_warnings", "partial", "failed", "cancelled")
#: terminal states whose mosaic holds every tile ("succeeded_with_warnings": some input points left out)
SUCCEEDED = ("succeeded", "succeeded_with_warnings")


class APIError(PointmillError):
    """An error answer of the service. ``status``, ``error`` (the server's type) and ``message``."""

    def __init__(self, status: int, message: str, error: str | None = None, body: Any = None):
        self.status = status
        self.message = message
        self.error = error
        self.body = body
        super().__init__(f"HTTP {status}{f' {error}' if error else ''}: {message}")


class SpecRejected(APIError, ValueError):
    """422: the spec is invalid. ``errors`` lists (field, message) pairs."""

    @property
    def errors(self) -> list[tuple[str, str]]:
        items = (self.body or {}).get("errors", []) if isinstance(self.body, dict) else []
        return [(e.get("field"), e.get("message")) for e in items]

    @property
    def fields(self) -> list[str]:
        return [f for f, _ in self.errors]


class Unauthorized(APIError, PermissionError):
    pass


class Forbidden(APIError, PermissionError):
    pass


class NotFound(APIError, LookupError):
    pass


class Conflict(APIError, RuntimeError):
    pass


class PayloadTooLarge(APIError, ValueError):
    pass


class ServerError(APIError, RuntimeError):
    pass


class ConnectionFailed(APIError, ConnectionError):
    pass


_BY_STATUS = {401: Unauthorized, 403: Forbidden, 404: NotFound, 409: Conflict, 413: PayloadTooLarge,
              422: SpecRejected}


def _raise_for(resp: httpx.Response) -> None:
    if resp.status_code < 400:
        return
    try:
        body = resp.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and "message" in body:
        message, error = str(body["message"]), body.get("error")
    else:
        message, error = (resp.text or resp.reason_phrase), None
    cls = _BY_STATUS.get(resp.status_code, ServerError if resp.status_code >= 500 else APIError)
    raise cls(resp.status_code, message, error, body)


@dataclass
class JobStatus:
    """A job as the service reports it."""

    id: str
    state: str
    data: dict = field(repr=False, default_factory=dict)

    @property
    def done(self) -> bool:
        return self.state in TERMINAL

    @property
    def succeeded(self) -> bool:
        """Every tile written (state ``succeeded`` or ``succeeded_with_warnings``)."""
        return self.state in SUCCEEDED

    @property
    def warnings(self) -> bool:
        """Ended ``succeeded_with_warnings``: some input points were left out (the report's ``lost_files``)."""
        return self.state == "succeeded_with_warnings"

    @property
    def progress(self) -> dict:
        return self.data.get("progress") or {}

    @property
    def chunks(self) -> dict:
        return self.data.get("chunks") or {}

    @property
    def error(self) -> str | None:
        return self.data.get("error")

    def __getitem__(self, k):
        return self.data[k]


class Job:
    def __init__(self, client: "Client", job_id: str, data: dict | None = None):
        self.client = client
        self.id = job_id
        self._last = JobStatus(job_id, (data or {}).get("state", "queued"), data or {})

    def __repr__(self):
        return f"<Job {self.id} {self._last.state}>"

    def status(self) -> JobStatus:
        d = self.client._request("GET", f"/jobs/{self.id}")
        self._last = JobStatus(d["id"], d["state"], d)
        return self._last

    @property
    def state(self) -> str:
        return self._last.state

    def cancel(self) -> JobStatus:
        d = self.client._request("POST", f"/jobs/{self.id}/cancel")
        self._last = JobStatus(d["id"], d["state"], d)
        return self._last

    def report(self) -> dict:
        return self.client._request("GET", f"/jobs/{self.id}/report")

    def chunks(self, state: str | None = None, limit: int = 100_000) -> list[dict]:
        params = {"limit": limit, **({"state": state} if state else {})}
        return self.client._request("GET", f"/jobs/{self.id}/chunks", params=params)["chunks"]

    def wait(self, progress: bool = False, *, poll: float = 1.0, timeout: float | None = None,
             stream=None) -> JobStatus:
        """Poll until the job ends; with ``progress`` draw a progress bar on ``stream`` (stderr).

        Raises :class:`TimeoutError` after ``timeout`` seconds (the job keeps running).
        """
        bar = ProgressBar(stream or sys.stderr) if progress else None
        t0 = time.monotonic()
        while True:
            st = self.status()
            if bar is not None:
                bar.update(st)
            if st.done:
                if bar is not None:
                    bar.close()
                return st
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise TimeoutError(f"job {self.id} still {st.state} after {timeout} s")
            time.sleep(poll)


class ProgressBar:
    """A job's progress bar, drawn by the one progress display (:class:`service.progress.ProgressDisplay`)."""

    def __init__(self, stream, width: int = 30):
        from .progress import ProgressDisplay

        self.width = width
        # on a terminal the line is rewritten at every poll; in a log, every 5 % of the work
        self.display = ProgressDisplay(stream, width=110)

    def render(self, st: JobStatus) -> str:
        p = st.progress
        total, done, failed = p.get("total"), p.get("done", 0), p.get("failed", 0)
        frac = p.get("fraction")  # running chunks counted by their stage (service.progress)
        if not isinstance(frac, (int, float)):
            frac = (done + failed) / total if total else 0.0
        n = int(round(max(0.0, min(1.0, frac)) * self.width))
        bar = "#" * n + "-" * (self.width - n)
        eta = p.get("eta_s")
        eta_s = "--:--" if eta is None else f"{int(eta) // 60:02d}:{int(eta) % 60:02d}"
        fail = f" {failed} failed" if failed else ""
        stages = p.get("stages") or {}
        running = (" (" + ", ".join(f"{k} {v}" if v > 1 else k for k, v in stages.items()) + ")") if stages else ""
        from .progress import mpts

        return (f"{st.id} [{bar}] {done}/{total if total is not None else '?'}{fail}{running} "
                f"{mpts(p.get('points_per_s') or 0)} Mpts/s left {eta_s} {st.state}")

    def update(self, st: JobStatus):
        p = st.progress
        frac = p.get("fraction")
        if not isinstance(frac, (int, float)):
            total = p.get("total")
            frac = (p.get("done", 0) + p.get("failed", 0)) / total if total else None
        self.display.show(self.render(st), final=st.done, fraction=frac)

    def close(self):
        self.display.close()


class Client:
    """``Client(url, token)``; ``http`` may be any ``httpx.Client`` (e.g. FastAPI's TestClient)."""

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 30.0, http: httpx.Client | None = None):
        self.url = url.rstrip("/")
        self.token = token
        self._http = http or httpx.Client(base_url=self.url, timeout=timeout)

    def close(self):
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _request(self, method: str, path: str, **kw) -> Any:
        headers = kw.pop("headers", {})
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            resp = self._http.request(method, path, headers=headers, **kw)
        except httpx.TransportError as exc:
            raise ConnectionFailed(0, f"cannot reach the pointmill service at {self.url}: {exc}") from None
        _raise_for(resp)
        return resp.json()

    def submit(self, spec) -> Job:
        """Submit a job: a :class:`~service.spec.JobSpec`, a dict, or the path of a job file."""
        if isinstance(spec, (str, Path)) and str(spec).endswith(".toml"):
            from .spec import JobSpec

            spec = JobSpec.from_toml(spec)
        if hasattr(spec, "model_dump"):
            spec = spec.model_dump(mode="json", exclude_none=True)
        d = self._request("POST", "/jobs", json=spec)
        return Job(self, d["id"], d)

    def job(self, job_id: str) -> Job:
        j = Job(self, job_id)
        j.status()
        return j

    def jobs(self, state: str | list[str] | None = None, limit: int = 100) -> list[Job]:
        params: dict[str, Any] = {"limit": limit}
        if state:
            params["state"] = [state] if isinstance(state, str) else list(state)
        d = self._request("GET", "/jobs", params=params)
        return [Job(self, j["id"], j) for j in d["jobs"]]

    def products(self) -> dict:
        return self._request("GET", "/products")

    def schedules(self) -> list[dict]:
        return self._request("GET", "/schedules")["schedules"]

    def health(self) -> dict:
        return self._request("GET", "/health")
