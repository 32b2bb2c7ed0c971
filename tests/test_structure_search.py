"""The automatic structure search on the captures shipped in data_synthetic/.

Each capture is fitted with the library's defaults (``structure="auto"``); the chosen structure
must be the one its ``ground_truth.json`` was rendered with, and the fitted images must reproduce
the capture (to 2e-4 relative RMSE noise-free -- the 1e-4 of fixed-structure fits is checked in
test_fit.py; to about the noise level otherwise).  The search
runs on a fixed 6000-sample subset, so captures share the compiled solves of common structures.
"""

import json
from pathlib import Path

import pytest

import openpbr_fit as opf

DATA = Path(__file__).resolve().parents[1] / "data_synthetic"
LAYER_OF = {"coat_weight": "coat", "fuzz_weight": "fuzz", "thin_film_weight": "thin_film",
            "emission_luminance": "emission", "specular_roughness_anisotropy": "anisotropic"}
NOISY = {"noisy": 0.0105, "srgb_png": 0.02}  # 1 % noise; 8-bit sRGB quantisation
NAMES = sorted(p.name for p in DATA.iterdir() if (p / "ground_truth.json").exists())


def true_structure(parameters: dict) -> str:
    base = "metal" if parameters.get("base_metalness", 0.0) == 1.0 else "dielectric"
    return "+".join([base] + sorted(layer for k, layer in LAYER_OF.items() if parameters.get(k, 0.0) > 0))


def test_every_shipped_capture_is_covered():
    assert len(NAMES) >= 10
    kinds = {true_structure(json.loads((DATA / n / "ground_truth.json").read_text())["parameters"]) for n in NAMES}
    assert {"dielectric", "metal", "dielectric+coat", "dielectric+fuzz", "metal+thin_film"} <= kinds


@pytest.mark.parametrize("name", NAMES)
def test_search_picks_the_true_structure(name):
    truth = json.loads((DATA / name / "ground_truth.json").read_text())["parameters"]
    r = opf.fit(DATA / name)
    labels = [c.label for c in r.candidates]
    assert r.candidate.label == true_structure(truth), labels
    assert r.metrics["relative_rmse"] <= NOISY.get(name, 2e-4)
    # a layer the search tried and removed leaves no fitted inputs behind: they are disabled, not free
    assert not set(r.free) & set(r.disabled), set(r.free) & set(r.disabled)
    assert not set(r.std_errors) & set(r.disabled)
    for a, b, _ in r.correlations:
        assert a.split("[")[0] not in r.disabled and b.split("[")[0] not in r.disabled
    if truth.get("coat_weight", 0.0) == 1.0 and truth.get("coat_ior") == truth.get("specular_ior", 1.5):
        # the base's specular lobe under a coat of the same IOR reflects nothing: its roughness, on a bound
        # or not, must be reported as undetermined rather than as a fitted value
        assert "specular_roughness" in r.undetermined


def test_noisy_metal_gains_no_layer(tmp_path):
    """The copper example with 1 % noise, rendered like data_synthetic/metal.  Each layer candidate lowers
    the cost only by fitting noise (and by its longer warm-started solve): without LAYER_MIN_GAIN the search
    took a thin film for structure (cost 0.02129 against the bare metal's 0.02136)."""
    examples = Path(__file__).parent / "data" / "openpbr_spec" / "examples"
    copper = opf.Material.load(examples / "open_pbr_copper.mtlx")
    cap = opf.write_capture(tmp_path / "copper", copper, DATA / "metal", noise=0.01, seed=1)
    r = opf.fit(cap)
    labels = [c.label for c in r.candidates]
    assert r.candidate.label == "metal", labels
    assert any("+thin_film" in l for l in labels)  # the layers were tried, and refused


def test_a_decided_round_does_not_wait_for_later_stragglers():
    """Once a candidate reaches the floor, candidates queued after it that still run are not waited for,
    while the ones queued before it are (the outcome does not depend on thread timing)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from openpbr_fit._fit import _gather_round, _Round

    release, started = threading.Event(), threading.Event()
    rnd = _Round(2)

    def floor_reached(seat):
        started.wait(30)
        seat.set()
        return "floor"

    def straggler(seat):
        started.set()
        release.wait(30)  # "compiling" until the test releases it
        return "straggler" if not seat.is_set() else "straggler (told the round is over)"

    pool = ThreadPoolExecutor(max_workers=2)
    try:
        futures = [pool.submit(floor_reached, rnd.seat(0)), pool.submit(straggler, rnd.seat(1))]
        got = _gather_round(futures, rnd, poll=0.01)
        assert got == ["floor"]
        assert not futures[1].done()  # returned while the later straggler still runs
    finally:
        release.set()
        pool.shutdown(wait=True)
    assert futures[1].result() == "straggler (told the round is over)"


def test_a_decided_round_waits_for_earlier_candidates():
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from openpbr_fit._fit import _gather_round, _Round

    release = threading.Event()
    rnd = _Round(2)

    def earlier(seat):
        release.wait(30)
        return "earlier" if not seat.is_set() else "wrongly stopped"

    def floor_reached(seat):
        seat.set()
        release.set()  # the earlier candidate finishes only after this one reached the floor
        return "floor"

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(earlier, rnd.seat(0)), pool.submit(floor_reached, rnd.seat(1))]
        got = _gather_round(futures, rnd, poll=0.01)
    assert got == ["earlier", "floor"]


def test_a_build_waits_beside_an_earlier_solve_only_in_a_round_that_built_nothing():
    """_Round.hold_build: in a round that has built nothing (a warm process), a later candidate's build waits
    while an earlier one is solving, and is cancelled once that one reaches the floor; once the round has
    built something, builds do not wait."""
    import threading
    import time as _time

    from openpbr_fit import _aot
    from openpbr_fit._fit import _Round

    rnd = _Round(2)
    first, second = rnd.seat(0), rnd.seat(1)
    solving, outcome = threading.Event(), []

    def earlier():
        first.begin()
        solving.set()
        _time.sleep(0.3)  # "solving" (not building)
        first.set()  # reaches the floor
        first.end()

    t = threading.Thread(target=earlier)
    t.start()
    solving.wait(10)
    t0 = _time.perf_counter()
    try:
        second.hold_build()
        outcome.append("built")
    except _aot.Cancelled:
        outcome.append("cancelled")
    waited = _time.perf_counter() - t0
    t.join()
    assert outcome == ["cancelled"]
    assert waited > 0.1  # it waited for the earlier solve instead of building beside it

    cold = _Round(3)
    cold.seat(0).hold_build()  # nothing before it: builds at once, and the round is now cold
    cold.seat(0).begin()  # ... and it is solving now
    t0 = _time.perf_counter()
    cold.seat(2).hold_build()  # a cold round: no waiting beside the earlier solve
    assert _time.perf_counter() - t0 < 0.1
    cold.seat(0).set()
    with pytest.raises(_aot.Cancelled):
        cold.seat(1).hold_build()
