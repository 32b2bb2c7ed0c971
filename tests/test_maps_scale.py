"""Spatially varying fits at scale: a capture read in bands of rows, a tile spread over several devices, and a fit
shared by two processes; each must give the maps of the plain fit of the same capture.

The capture is a 24 x 24-pixel window of the relief's ground truth (as ``test_maps_fit``'s ``small_capture``), with
1 % noise so that the shared steps run (a noise-free fit stops at the floor before its first).  The devices and the
processes are separate Python processes: XLA's device count and ``jax.distributed`` are set before JAX starts.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit._maps import MaterialMaps
from openpbr_fit._spatial import MapsConfig, MemoryBudget, SpatialSearch
from openpbr_fit._spatial._bands import parse_bytes

from test_maps_fit import _window_scene, _window_truth

ROOT = Path(__file__).resolve().parents[1]
TOLERANCE = 2e-3
"""The maps' largest difference allowed (float32 solves whose sums run in another order)."""


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scale")
    (folder / "scene.json").write_text(json.dumps(_window_scene()))
    return opf.write_capture(folder / "capture", _window_truth(), folder / "scene.json", noise=0.01, seed=5)


CONFIG = MapsConfig(search=SpatialSearch(texels=256))
"""A search subset smaller than the capture: the whole capture's fit is then its own stage, over the bands."""


@pytest.fixture(scope="module")
def plain(capture):
    """The fit with every texel in memory (one band, kept)."""
    lines = []
    result = opf.fit_maps(capture, structure="dielectric", log=lines.append, config=CONFIG)
    assert any("in 1 bands" in line and "kept" in line for line in lines), lines
    return result


def largest_difference(a: MaterialMaps, b: MaterialMaps) -> float:
    assert set(a.maps) == set(b.maps)
    return max(float(np.max(np.abs(np.asarray(a.maps[n], float) - np.asarray(b.maps[n], float)))) for n in a.maps)


def test_a_capture_read_in_bands_on_every_pass_gives_the_fit_in_memory(capture, plain):
    lines = []
    banded = opf.fit_maps(capture, structure="dielectric", log=lines.append, config=CONFIG,
                          memory=MemoryBudget(band_rows=5, keep=False))
    assert any("in 5 bands of 5 rows (read again on every pass)" in line for line in lines), lines
    assert plain.metrics["shared_steps"] > 0  # (the shared sums over the bands were used)
    assert banded.texels == plain.texels == 24 * 24
    assert largest_difference(banded.material, plain.material) < TOLERANCE
    assert np.array_equal(banded.material.coverage, plain.material.coverage)
    assert abs(banded.material.material["specular_ior"] - plain.material.material["specular_ior"]) < TOLERANCE
    assert {n: e.decision for n, e in banded.decisions.items()} == {n: e.decision for n, e in plain.decisions.items()}


def _run(code: str, env: dict, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_a_tile_spread_over_two_devices_gives_the_one_device_fit(capture, plain, tmp_path):
    code = f"""
import sys, jax
sys.path.insert(0, {str(ROOT)!r})
assert jax.local_device_count() == 2, jax.local_devices()
import openpbr_fit as opf
from openpbr_fit._spatial import MapsConfig, SpatialSolver
cfg = MapsConfig(solver=SpatialSolver(devices=2))  # (its search's subset is every texel: one tile shape to compile)
r = opf.fit_maps({str(capture)!r}, structure="dielectric", config=cfg)
r.save({str(tmp_path / 'two')!r})
"""
    done = _run(code, {"XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert largest_difference(MaterialMaps.load(tmp_path / "two"), plain.material) < TOLERANCE


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_share_a_fit_and_the_first_writes_its_maps(capture, plain, tmp_path):
    out = tmp_path / "maps"
    port = _free_port()
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from openpbr_fit._cli import main; "
            f"sys.exit(main(['fit', {str(capture)!r}, '--maps', {str(out)!r}, '--distributed', '--structure', "
            f"'dielectric', '--no-cache', '--quiet']))")
    env = {"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_NUM_PROCESSES": "2", "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, "-c", code], env={**os.environ, **env, "JAX_PROCESS_ID": str(i)},
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    results = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err[-3000:]
    shared = MaterialMaps.load(out)
    assert shared.fit["processes"] == 2 and shared.fit["texels"] == 24 * 24
    assert largest_difference(shared, plain.material) < TOLERANCE
    assert np.array_equal(shared.coverage, plain.material.coverage)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]  # (one output, nothing staged left behind)


def test_bands_without_a_usable_pixel_are_left_out_and_the_rest_are_the_full_load(capture, tmp_path):
    import shutil

    import OpenImageIO as oiio

    from openpbr_fit._spatial._bands import TexelBands
    from openpbr_fit._spatial._layout import texels_of

    folder = tmp_path / "masked"
    shutil.copytree(capture, folder)
    mask = np.full((24, 24, 1), 255, np.uint8)
    mask[:7] = 0  # (the first band, rows 0-4, and two rows of the second are masked)
    image = oiio.ImageBuf(mask)
    assert image.write(str(folder / "mask.png"))
    doc = json.loads((folder / "capture.json").read_text())
    doc["mask"] = "mask.png"
    (folder / "capture.json").write_text(json.dumps(doc))
    bands = TexelBands.of_capture(folder, 0.01, MemoryBudget(band_rows=5, keep=False))
    assert len(bands) == 4 and bands.count == 17 * 24 and bands.index.min() == 7 * 24
    assert [b - a for a, b in bands.bounds] == [3 * 24, 5 * 24, 5 * 24, 4 * 24]
    every = bands.take(np.arange(bands.count))
    whole = texels_of(opf.load_capture(folder), 0.01)
    assert np.array_equal(every.index, whole.index) and np.array_equal(every.present, whole.present)
    for name, a in whole.arrays.items():  # (the weights' floors: a sum over the bands, not one mean)
        np.testing.assert_allclose(every.arrays[name], a, rtol=1e-12, err_msg=name)


def test_the_smoothness_prior_is_refused_where_the_bands_are_read_again(capture):
    with pytest.raises(ValueError, match="smoothness prior needs every texel .* read again on every pass"):
        opf.fit_maps(capture, structure="dielectric", smooth=0.01, memory=MemoryBudget(band_rows=5, keep=False))


def test_memory_budget_sizes_are_read_and_bad_ones_refused():
    assert parse_bytes("4G") == 4 * 2 ** 30 and parse_bytes("512m") == 512 * 2 ** 20
    assert parse_bytes("1.5GiB") == int(1.5 * 2 ** 30) and parse_bytes(str(2 ** 27)) == 2 ** 27
    for bad in ("lots", "4Q", "-1G", "10M", "nan"):
        with pytest.raises(ValueError, match="--memory-budget"):
            parse_bytes(bad)
    for fields in ({"total": 1000}, {"kept": 0.0}, {"reading": 1.5}, {"band_rows": 0}):
        with pytest.raises(ValueError, match="memory budget"):
            MemoryBudget(**fields)
    band, keep = MemoryBudget(2 ** 30).plan(rows=2048, width=2048, slots=16, lights=1, read_bytes_per_row=2 ** 20)
    assert not keep and 1 <= band < 2048  # (2048² texels of 16 images do not fit 1 GiB)
    band, keep = MemoryBudget(2 ** 30).plan(rows=24, width=24, slots=16, lights=1, read_bytes_per_row=2 ** 12)
    assert keep and band == 24


def test_scale_options_are_refused_without_maps(capture, tmp_path):
    from openpbr_fit._cli import main

    assert main(["fit", str(capture), "-o", str(tmp_path / "m.json"), "--memory-budget", "4G"]) == 2
    assert main(["fit", str(capture), "-o", str(tmp_path / "m.json"), "--distributed"]) == 2
    assert main(["fit", str(capture), "--maps", str(tmp_path / "o"), "--memory-budget", "lots"]) == 2
    assert not any(tmp_path.iterdir())
