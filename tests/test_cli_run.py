"""The CLI end to end on a real dask.distributed LocalCluster, and job-file validation."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.service.cli import main
from pointmill.service.spec import JobSpec, SpecError
from pointmill.testing.synthetic import write_scene

BOUNDS = (500000.0, 5700000.0, 500200.0, 5700200.0)


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    scene, paths = write_scene(root / "tiles", seed=11, kind="urban", bounds=BOUNDS, density=4.0, tile=100.0)
    return scene, root


@pytest.mark.cluster
def test_run_inputs_on_local_cluster_equals_serial_run(tiles, capsys):
    scene, root = tiles
    out = root / "cli.zarr"
    rc = main(["run", "--input", str(root / "tiles"), "--out", str(out), "--tile", "100", "--cell", "1",
               "--workers", "1", "--quiet"])
    assert rc == 0
    text = capsys.readouterr()
    assert "state: succeeded" in text.out and str(out) in text.out
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["proj:epsg"] == 25832  # the inputs' CRS, since --crs was not given
    # same job, serially in this process: identical mosaic, cell by cell
    from pointmill.service.job import run_serial

    spec = JobSpec.parse({**g.attrs["pointmill:spec"], "output": str(root / "serial.zarr")})
    run_serial(spec)
    s = zarr.open_group(str(root / "serial.zarr"), mode="r")
    # each file holds its half-open tile (the synthetic writer rounds nothing onto a tile's east or
    # north edge): the data's closed extent needs no extra row or column of tiles
    assert list(g.attrs["pointmill:layout"]["tiles"]) == [5000, 57000, 5001, 57001]
    for name in ("dsm", "dtm", "chm"):
        a, b = np.asarray(g[name][:]), np.asarray(s[name][:])
        assert np.isfinite(a).mean() > 0.99
        np.testing.assert_array_equal(a, b)
    # xarray + rioxarray see coordinates and the CRS
    import rioxarray  # noqa: F401
    import xarray as xr

    ds = xr.open_zarr(str(out))
    assert ds.rio.crs.to_epsg() == 25832
    assert float(ds.x[0]) == 500000.5 and float(ds.y[0]) == 5700199.5
    assert ds.dtm.rio.transform().a == 1.0


def test_job_file_errors_name_the_field(tmp_path):
    bad = tmp_path / "job.toml"
    bad.write_text('catalog = "c.sqlite"\noutput = "o.zarr"\ncrs = "EPSG:25832"\ncell = -1\n'
                   'products = ["dsm", "lai"]\n[ground]\nmethod = "smrf"\nslope = "steep"\n')
    with pytest.raises(SpecError) as e:
        JobSpec.from_toml(bad)
    fields = {f for f, _ in e.value.errors}
    assert {"cell", "products", "ground"} <= {f.split(".")[0] for f in fields}
    assert "slope" in str(e.value)
    # and the CLI fails before any work, naming them, with exit code 2
    rc = main(["run", str(bad)])
    assert rc == 2


def test_unknown_crs_and_geographic_crs_refused():
    base = {"catalog": "c.sqlite", "output": "o.zarr"}
    with pytest.raises(SpecError, match="crs"):
        JobSpec.parse({**base, "crs": "EPSG:999999"})
    with pytest.raises(SpecError, match="not projected"):
        JobSpec.parse({**base, "crs": "EPSG:4326"})


def test_catalog_scan_command(tiles, capsys, tmp_path):
    _, root = tiles
    rc = main(["catalog", "scan", str(root / "tiles"), "--db", str(tmp_path / "c.sqlite")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "4 added" in out and "0 quarantined" in out
    rc = main(["catalog", "list", "--db", str(tmp_path / "c.sqlite")])
    assert rc == 0 and capsys.readouterr().out.count("EPSG:25832") == 4
