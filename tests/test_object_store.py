"""Mosaics in object storage: ``s3://`` URLs through fsspec (s3fs), against a local S3-compatible
server on 127.0.0.1 (moto's server mode). The endpoint and the credentials come from the
environment (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``...), as for any boto client; never
from the job. The same job written to local disk and to S3 gives identical arrays, every one
of them, overviews included; resume, replace, the service and the failed-tile reset work there
too."""
from __future__ import annotations

import logging
import os
import socket

import numpy as np
import pytest

pytestmark = pytest.mark.cluster

B = (500000.0, 5700000.0, 500200.0, 5700200.0)
BUCKET = "mosaics"


@pytest.fixture(scope="module")
def s3():
    pytest.importorskip("s3fs")
    moto_server = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import boto3

    boto3.client("s3").create_bucket(Bucket=BUCKET)
    yield f"s3://{BUCKET}"
    server.stop()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import write_scene

    root = tmp_path_factory.mktemp("s3scene")
    write_scene(root / "laz", seed=8, bounds=B, density=3, tile=100)
    with Catalog(root / "cat.sqlite") as c:
        scan(c, [root / "laz"])
    return root


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def spec(scene, output, **kw):
    from pointmill.service.spec import JobSpec

    return JobSpec.parse({"catalog": str(scene / "cat.sqlite"), "output": str(output), "crs": "EPSG:25832",
                          "tile": 100.0, "cell": 1.0, "noise": {"enabled": False}, **kw})


def arrays(location) -> dict[str, np.ndarray]:
    """Every array of a mosaic at a path or URL (through the mosaic's own store), overviews included."""
    import zarr

    from pointmill.workers.store import open_store

    out = {}

    def walk(g, prefix):
        for name, a in g.arrays():
            out[prefix + name] = np.asarray(a[...])
        for name, sub in g.groups():
            if name != "pointmill_ledger":
                walk(sub, f"{prefix}{name}/")

    walk(zarr.open_group(open_store(location).zarr(read_only=True), mode="r"), "")
    return out


def assert_same(a, b):
    a, b = arrays(a), arrays(b)
    assert sorted(a) == sorted(b) and any("overviews" in k for k in a)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    return a


@pytest.fixture(scope="module")
def local(scene, client):
    from pointmill.service.jobs import run

    r = run(spec(scene, scene / "local.zarr"), client=client)
    assert r.state.value == "succeeded" and r.total == 4
    return scene / "local.zarr"


def test_the_same_job_on_local_disk_and_on_s3_gives_identical_arrays(scene, client, s3, local):
    from pointmill.service.jobs import run
    from pointmill.workers.mosaic import Mosaic
    from pointmill.workers.store import open_store
    from pointmill.workers.writer import read_attrs

    url = f"{s3}/city.zarr"
    r = run(spec(scene, url), client=client)
    assert r.state.value == "succeeded" and r.done == 4 and r.failed == 0
    got = assert_same(url, local)
    assert len(got) >= 10 and np.isfinite(got["dtm"]).all()
    attrs = read_attrs(url)  # the report, the spec and the record of done tiles are there too
    assert attrs["pointmill:report"]["state"] == "succeeded" and attrs["pointmill:report"]["points"] == r.points
    assert attrs["pointmill:spec"]["output"] == url
    m = Mosaic.open(url)
    np.testing.assert_array_equal(m.read("dtm", m.level_for("dtm", 2.0)).data, arrays(local)["overviews/1/dtm"])
    assert open_store(url).gdal("dtm") == f'ZARR:"/vsis3/{BUCKET}/city.zarr":/dtm'


def test_resume_and_replace_on_s3(scene, client, s3, local):
    from pointmill.service.jobs import run
    from pointmill.service.spec import SpecError

    url = f"{s3}/modes.zarr"
    assert run(spec(scene, url), client=client).state.value == "succeeded"
    with pytest.raises(SpecError, match="mode = 'resume' finishes it"):
        run(spec(scene, url), client=client)  # mode = 'full' never overwrites
    r = run(spec(scene, url, mode="resume"), client=client)
    assert r.state.value == "succeeded" and (r.skipped, r.done) == (4, 0)  # the record of done tiles, on S3
    r = run(spec(scene, url, mode="replace", tile=50.0), client=client)
    assert r.state.value == "succeeded" and r.done + r.empty == 16
    ref = run(spec(scene, scene / "local50.zarr", tile=50.0), client=client)
    assert ref.state.value == "succeeded"
    assert_same(url, scene / "local50.zarr")


def test_a_failed_tile_is_reset_on_s3_too(scene, client, s3, local):
    from pointmill.service.job import prepare_job
    from pointmill.workers.pipeline import run_chunk
    from pointmill.workers.writer import MosaicWriter

    url = f"{s3}/reset.zarr"
    prepared = prepare_job(spec(scene, url))
    for task in prepared.tasks():
        run_chunk(task, prepared.context)
    prepared.clear_tile("t_5000_57001")  # what the driver does for a chunk failed for good
    got, want = arrays(url), arrays(local)
    n = 100
    for k in ("dsm", "dtm", "chm", "dtm_filled"):
        blank = got[k][:n, :n]
        assert ((blank == 255) if k == "dtm_filled" else np.isnan(blank)).all(), k
        np.testing.assert_array_equal(got[k][:, n:], want[k][:, n:], err_msg=k)
        np.testing.assert_array_equal(got[k][n:, :n], want[k][n:, :n], err_msg=k)
    assert isinstance(MosaicWriter(url, prepared.layout), MosaicWriter)


def test_the_service_writes_into_an_s3_output_root(scene, client, s3, local, tmp_path):
    import time

    from pointmill.service.config import load_settings
    from pointmill.service.server import Service

    s = load_settings(None, store=str(tmp_path / "svc.sqlite"), poll_interval=0.05, auth=False,
                      input_roots=[str(scene)], output_roots=[f"{s3}/served/"])
    svc = Service(s, client=client)
    svc.start()
    try:
        job = svc.submit({"catalog": str(scene / "cat.sqlite"), "output": f"{s3}/served/city.zarr",
                          "crs": "EPSG:25832", "tile": 100.0, "cell": 1.0, "noise": {"enabled": False}})
        while not (rec := svc.store.get_job(job.id)).state.terminal:
            time.sleep(0.05)
        assert rec.state.value == "succeeded", rec.error
        assert_same(f"{s3}/served/city.zarr", local)
        from pointmill.service.spec import SpecError

        with pytest.raises(SpecError, match="output"):  # outside the root
            svc.submit({"catalog": str(scene / "cat.sqlite"), "output": f"{s3}/elsewhere.zarr", "crs": "EPSG:25832"})
    finally:
        svc.stop()
