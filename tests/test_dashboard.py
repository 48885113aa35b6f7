"""The service's own LocalCluster listens only on the loopback, and its dashboard (off by
default) on the service's address: nothing on 0.0.0.0."""
from __future__ import annotations

import os
import socket

import psutil
import pytest

from pointmill.service.config import load_settings
from pointmill.service.server import Service
from pointmill.service.store import MemoryStore


def _listening() -> list[tuple[str, int]]:
    pids = {os.getpid()} | {c.pid for c in psutil.Process().children(recursive=True)}
    return [(c.laddr.ip, c.laddr.port) for c in psutil.net_connections("tcp")
            if c.status == psutil.CONN_LISTEN and c.pid in pids]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cluster_options():
    off = Service(load_settings(None, store=":memory:", host="0.0.0.0"), store=MemoryStore()).cluster_options()
    assert off == {"host": "127.0.0.1", "dashboard_address": None,
                   "scheduler_kwargs": {"dashboard": False, "dashboard_address": "127.0.0.1:0"}}
    on = Service(load_settings(None, store=":memory:", host="10.1.2.3", dashboard=True, dashboard_port=9999),
                 store=MemoryStore()).cluster_options()
    assert on["dashboard_address"] == "10.1.2.3:9999" and on["host"] == "127.0.0.1"
    v6 = Service(load_settings(None, store=":memory:", host="::1", dashboard=True), store=MemoryStore())
    assert v6.cluster_options()["dashboard_address"] == "[::1]:8787"


@pytest.mark.cluster
@pytest.mark.parametrize("dashboard", [False, True])
def test_the_service_cluster_binds_nothing_beyond_its_address(dashboard):
    import httpx

    port = _free_port()
    before = set(_listening())
    svc = Service(load_settings(None, store=":memory:", host="127.0.0.1", n_workers=1, dashboard=dashboard,
                                dashboard_port=port), store=MemoryStore())
    try:
        svc.dask_client()
        opened = set(_listening()) - before
        assert opened, "the cluster listens somewhere"
        assert all(ip == "127.0.0.1" for ip, _ in opened), opened
        if dashboard:
            assert ("127.0.0.1", port) in opened
            assert httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).text == "ok"
        else:
            assert ("127.0.0.1", port) not in opened
    finally:
        svc.stop()
