"""The automatic structure search on the captures shipped in data_synthetic/.

Each capture is fitted with the library's defaults (``structure="auto"``); the chosen structure
must be the one its ``ground_truth.json`` was rendered with, and the fitted images must reproduce
the capture (to 2e-4 relative RMSE noise-free -- the 1e-4 of fixed-structure fits is checked in
test_fit.py; to about the noise level otherwise).  The search
runs on a fixed 6000-sample subset, so captures share the compiled solves of common structures.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit import fitting
from openpbr_fit.fitting import FitConfig, NoiseConfig, SearchConfig

SEARCH = SearchConfig()
FILM_FIRST_CHROMA, FUZZ_FIRST_EXCESS, LAYER_MIN_GAIN = SEARCH.film_first_chroma, SEARCH.fuzz_first_excess, \
    SEARCH.layer_min_gain
ROUNDING_SHARE, SEARCH_PAIRS = NoiseConfig().rounding_share, SEARCH.pairs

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
    # what is left is noise, rounding or below the significance floor: no misfit is reported
    assert not any("misfit" in w for w in r.warnings), r.warnings
    if name == "noisy":
        # the dielectric base fits to the noise: no layer is tried
        assert sorted(labels) == ["dielectric+anisotropic", "metal+anisotropic"], labels
        base = next(c for c in r.candidates if c.base == "dielectric")
        assert base.ends_search and base.whiteness.white and base.within_rounding is None  # (an EXR: no bound)
    if name == "srgb_png":
        # the dielectric base fits to the 8-bit rounding (over the training and the held-out pixels alike); where
        # that falls just short of the share that ends the search, the layers are tried and none earns its place
        base = next(c for c in r.candidates if c.base == "dielectric")
        assert base.within_rounding >= ROUNDING_SHARE - 0.005 and base.rounding_excess <= LAYER_MIN_GAIN
        assert all(c.heldout_cost >= (1 - SEARCH.heldout_gain) * base.heldout_cost for c in r.candidates
                   if c.layers != base.layers and c.base == "dielectric"), labels
    layers = set(true_structure(truth).split("+")[1:]) & {"coat", "fuzz", "thin_film"}
    if layers:  # the better base's residual is chromatic under a thin film only (see SearchConfig.film_first_chroma)
        better = min((c for c in r.candidates if set(c.layers) <= {"anisotropic", "emission"}), key=lambda c: c.bic)
        assert (better.chroma > FILM_FIRST_CHROMA) == ("thin_film" in layers), better.chroma
        if "thin_film" not in layers:  # ... and the data outshine it at grazing views under fuzz only
            assert (better.grazing_excess > FUZZ_FIRST_EXCESS) == ("fuzz" in layers), better.grazing_excess
    # a layer the search tried and removed leaves no fitted inputs behind: they are disabled, not free
    assert not set(r.free) & set(r.disabled), set(r.free) & set(r.disabled)
    assert not set(r.std_errors) & set(r.disabled)
    for a, b, _ in r.correlations:
        assert a.split("[")[0] not in r.disabled and b.split("[")[0] not in r.disabled
    if truth.get("coat_weight", 0.0) == 1.0 and truth.get("coat_ior") == truth.get("specular_ior", 1.5):
        # the base's specular lobe under a coat of the same IOR reflects nothing: its roughness, on a bound
        # or not, must be reported as undetermined rather than as a fitted value
        assert "specular_roughness" in r.undetermined


def test_the_sequential_runner_chooses_as_the_threaded_one():
    """FitConfig(workers=1) runs every candidate in turn in the caller's thread: the search read without threads.
    A round's outcome does not depend on the order its candidates end in, so it chooses the same structure and
    the same values, to the last bit (the same compiled functions on the same inputs)."""
    threaded = opf.fit(DATA / "fuzzy_fabric")
    sequential = opf.fit(DATA / "fuzzy_fabric", config=FitConfig(workers=1))
    assert sequential.candidate.label == threaded.candidate.label == "dielectric+fuzz"
    assert sequential.parameters == threaded.parameters
    # in turn, the round stops at the first candidate that reaches the floor: none queued after it is tried
    rounds = [c.label for c in sequential.candidates if "fuzz" in c.label or "coat" in c.label or "film" in c.label]
    assert rounds[-1] == "dielectric+anisotropic+fuzz", rounds


def _grid_samples(width, height, images):
    """Samples of every pixel of ``images`` images of width x height (only their indices matter here)."""
    from openpbr_fit._capture import Samples, SamplesMeta

    n = width * height * images
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    meta = SamplesMeta(source="capture", width=width, height=height, lights_per_image=(1,) * images)
    return Samples.from_arrays(up, up[:, None, :], np.ones((n, 3)), pixel=np.tile(np.arange(width * height), images),
                               image=np.repeat(np.arange(images), width * height), meta=meta)


def test_neighbour_pairs_stay_within_a_row_and_an_image():
    _neighbour_pairs = fitting.neighbour_pairs

    w, h = 5, 4
    s = _grid_samples(w, h, 2)
    sel = np.random.default_rng(1).permutation(len(s))  # any order of the samples
    pairs = _neighbour_pairs(s, sel)
    image, pixel = np.asarray(s.image)[sel], np.asarray(s.pixel)[sel]
    a, b = pairs[:, 0], pairs[:, 1]
    assert np.all(image[a] == image[b])
    row_a, col_a, row_b, col_b = pixel[a] // w, pixel[a] % w, pixel[b] // w, pixel[b] % w
    assert np.all(np.abs(row_a - row_b) + np.abs(col_a - col_b) == 1)  # 4-neighbours only
    assert len(pairs) == 2 * ((w - 1) * h + w * (h - 1))  # and all of them, once
    assert len({tuple(sorted(p)) for p in pairs.tolist()}) == len(pairs)
    # a sample without its neighbour in the selection has no pair; data without images pair each sample with its
    # two nearest in direction space (fitting.direction_pairs; test_selection.py)
    assert len(_neighbour_pairs(s, sel[::2])) < len(pairs) // 2
    table = Samples_without_images(s)
    table_pairs = _neighbour_pairs(table, np.arange(len(table)))
    np.testing.assert_array_equal(table_pairs, fitting.direction_pairs(np.asarray(table.wo), np.asarray(table.wi)[:, 0]))


def Samples_without_images(s):
    from openpbr_fit._capture import SamplesMeta

    return type(s).from_arrays(np.asarray(s.wo), np.asarray(s.wi), np.asarray(s.observed), meta=SamplesMeta(source="table"))


def test_whiteness_tells_noise_from_a_smooth_misfit():
    _neighbour_pairs, _whiteness = fitting.neighbour_pairs, fitting.whiteness

    w, h = 96, 96  # 55000 pairs: about the 64x64x12 captures' (the test runs over every sample)
    s = _grid_samples(w, h, 3)
    everything = np.arange(len(s))
    pairs = _neighbour_pairs(s, everything)
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(len(s), 3))
    x = (np.asarray(s.pixel) % w) / w
    smooth = np.sin(6.0 * x)[:, None] * np.array([1.0, 0.5, 0.2])
    assert _whiteness(0.01 * noise, pairs).white
    # noise whose level varies tenfold across the image is still noise
    assert _whiteness(0.01 * noise * (1 + 9 * x)[:, None], pairs).white
    # a smooth misfit worth 2 % of the residual's variance (what a layer must gain to be kept) is not, nor
    # can the search's subset of 6000 samples show that noise alone is white: it only does not contradict it
    mixed = _whiteness(0.01 * noise + 0.0025 * smooth, pairs)
    assert not mixed.white and mixed.z > 3 and 0.01 < mixed.correlation < 0.05
    sub = np.sort(rng.choice(len(s), 6000, replace=False))
    few = _whiteness(0.01 * noise[sub], _neighbour_pairs(s, sub))
    assert few.plausible and not few.white and 1000 < few.pairs < 3000
    assert not _whiteness(smooth, pairs).white and _whiteness(smooth, pairs).correlation > 0.9
    # a misfit confined to single pixels (a highlight narrower than a pixel) correlates with no
    # neighbour, but stands out from its neighbours as noise does not
    spikes = 0.01 * noise
    spikes[rng.choice(len(s), 20, replace=False)] += 1.0
    spiky = _whiteness(spikes, pairs)
    assert abs(spiky.correlation) < 0.05 and spiky.isolation > 4 * _whiteness(noise, pairs).isolation
    assert not spiky.white
    # too few pairs decide nothing; no pairs or a zero residual give no test at all
    assert not _whiteness(0.01 * noise[:40], _neighbour_pairs(s, everything[:40])).white
    assert _whiteness(noise, None) is None and _whiteness(np.zeros_like(noise), pairs) is None


def test_chroma_measures_the_colour_of_the_smooth_misfit_only():
    _chroma, _neighbour_pairs = fitting.chroma, fitting.neighbour_pairs

    w, h = 64, 64
    s = _grid_samples(w, h, 2)
    pairs = _neighbour_pairs(s, np.arange(len(s)))
    rng = np.random.default_rng(2)
    noise = 0.01 * rng.normal(size=(len(s), 3))  # its channels differ: 2/3 of its energy is chromatic
    x = (np.asarray(s.pixel) % w) / w
    grey = np.sin(5.0 * x)[:, None] * np.ones(3)
    hue = np.sin(5.0 * x)[:, None] * np.array([1.0, -0.5, -0.5])  # a shift of hue: no mean over the channels
    assert _chroma(noise, None) == pytest.approx(2.0 / 3.0, abs=0.02)  # without pairs, noise counts
    assert abs(_chroma(noise + 0.05 * grey, pairs)) < 0.05  # with pairs it drops out
    assert _chroma(noise + 0.05 * hue, pairs) > 0.95
    assert _chroma(noise + 0.05 * (grey + hue), pairs) == pytest.approx(1.0 / 3.0, abs=0.03)  # 1.5 / (3 + 1.5)
    assert _chroma(np.zeros_like(noise), pairs) is None and _chroma(np.full_like(noise, np.nan), pairs) is None


def test_a_round_queues_the_thin_film_first_on_a_chromatic_residual():
    LAYERS, _layer_order = fitting.LAYERS, fitting.layer_order

    assert _layer_order(None) == LAYERS and _layer_order(FILM_FIRST_CHROMA) == LAYERS
    first = _layer_order(FILM_FIRST_CHROMA + 0.01)
    assert first[0] == "thin_film" and sorted(first) == sorted(LAYERS)
    assert _layer_order(0.9, ("coat", "fuzz")) == ("coat", "fuzz")


def test_a_round_queues_the_fuzz_before_the_coat_where_grazing_views_are_too_dark():
    LAYERS, _grazing_excess, _layer_order = fitting.LAYERS, fitting.grazing_excess, fitting.layer_order

    assert _layer_order(None, parent_grazing=FUZZ_FIRST_EXCESS) == LAYERS
    order = _layer_order(None, parent_grazing=FUZZ_FIRST_EXCESS + 0.01)
    assert order.index("fuzz") < order.index("coat") and sorted(order) == sorted(LAYERS)
    both = _layer_order(FILM_FIRST_CHROMA + 0.1, parent_grazing=1.0)
    assert both[:3] == ("thin_film", "fuzz", "coat")
    assert _layer_order(None, ("coat", "thin_film"), parent_grazing=1.0) == ("coat", "thin_film")
    # the mean of -r over the views beyond 60 degrees; noise averages out
    rng = np.random.default_rng(4)
    theta = np.radians(rng.uniform(0.0, 89.0, 4000))
    wo = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=-1)
    r = np.where((theta > np.radians(60.0))[:, None], -0.12, 0.05) + 0.01 * rng.normal(size=(4000, 3))
    assert _grazing_excess(r, wo) == pytest.approx(0.12, abs=0.002)
    assert _grazing_excess(r[theta < 1.0], wo[theta < 1.0]) is None  # no grazing view
    assert _grazing_excess(np.full_like(r, np.nan), wo) is None


def test_search_subset_of_a_large_capture_holds_neighbour_pairs():
    big = _grid_samples(160, 160, 3)  # 76800 samples: a random 6000 hold few neighbour pairs
    pairs = fitting.neighbour_pairs(big, np.arange(len(big)))
    subset = fitting.search_subset(len(big), pairs)
    assert len(subset) == SEARCH.samples and np.all(np.diff(subset) > 0)
    assert len(fitting.neighbour_pairs(big, subset)) >= SEARCH.pairs
    plain = np.sort(np.random.default_rng(0).choice(len(big), SEARCH.samples, replace=False))
    assert len(fitting.neighbour_pairs(big, plain)) < SEARCH.pairs
    # where the random subset already holds enough pairs (a 64x64 capture), it is kept as it is
    small = _grid_samples(64, 64, 8)
    sub = fitting.search_subset(len(small), fitting.neighbour_pairs(small, np.arange(len(small))))
    np.testing.assert_array_equal(sub, np.sort(np.random.default_rng(0).choice(len(small), SEARCH.samples,
                                                                                replace=False)))


def _noisy_copper_capture(folder, **changes):
    """The copper example (with ``changes``) and 1 % noise, rendered like data_synthetic/metal."""
    copper = opf.Material.load(Path(__file__).parent / "data" / "openpbr_spec" / "examples" / "open_pbr_copper.mtlx")
    return opf.write_capture(folder, opf.Material({**copper.parameters, **changes}), DATA / "metal", noise=0.01,
                             seed=1)


@pytest.fixture(scope="module")
def noisy_copper(tmp_path_factory):
    """The copper example with 1 % noise, rendered like data_synthetic/metal."""
    return _noisy_copper_capture(tmp_path_factory.mktemp("noisy") / "copper")


def test_noisy_metal_gains_no_layer(noisy_copper):
    """With the noise test off, every layer candidate is tried: each lowers the cost only by fitting noise
    (and by its longer warm-started solve), and without LAYER_MIN_GAIN the search took a thin film for
    structure (cost 0.02129 against the bare metal's 0.02136)."""
    # (z = -inf: no residual is even plausibly noise, so the test over more samples never runs)
    r = opf.fit(noisy_copper, config=FitConfig(noise=NoiseConfig(z=-math.inf)))
    labels = [c.label for c in r.candidates]
    assert r.candidate.label == "metal", labels
    assert any("+thin_film" in l for l in labels)  # the layers were tried, and refused


@pytest.fixture(scope="module")
def noisy_rough_copper(tmp_path_factory):
    """The copper example at roughness 0.15 (as data_synthetic/metal) with 1 % noise."""
    return _noisy_copper_capture(tmp_path_factory.mktemp("noisy") / "rough_copper", specular_roughness=0.15)


def test_noisy_metal_ends_the_search_at_the_noise(noisy_rough_copper):
    """The bare metal's residual is white noise: the search ends there, without a layer round, and the
    result says that its residual is noise.  (On the example's own copper, roughness 0.02, the noise sits in
    the few pixels of a narrow highlight: the correlation's error over every sample is 0.012 and the test
    cannot show the residual white, so the search goes on to the layers, as test_noisy_metal_gains_no_layer
    checks.)"""
    r = opf.fit(noisy_rough_copper)
    labels = sorted(c.label for c in r.candidates)
    assert r.candidate.label == "metal"
    assert labels == ["dielectric+anisotropic", "metal+anisotropic"], labels
    metal = next(c for c in r.candidates if c.base == "metal")
    assert metal.whiteness is not None and metal.whiteness.white
    assert metal.whiteness.z < 2.0  # (its correlation, -0.1, has a wide error: the noise is 1 % of
    # the highlight's level and far less elsewhere)
    # the dielectric base misfits the metal smoothly: its residual is anything but white
    dielectric = next(c for c in r.candidates if c.base == "dielectric")
    assert not dielectric.whiteness.white and dielectric.whiteness.z > 10
    sec = r.fit_section()
    assert sec["residual_whiteness"]["neighbour_correlation"] == pytest.approx(r.whiteness.correlation, abs=1e-4)
    assert metal.ends_search and not dielectric.ends_search
    # the test ran over every sample of the capture (not only the search's subset), as does the final one
    assert r.whiteness.white and r.whiteness.pairs == metal.whiteness.pairs > 10 * SEARCH_PAIRS
    assert all("residual_whiteness" in c for c in sec["candidates"])
    assert "white" in repr(r)
    assert not any("misfit" in w for w in r.warnings), r.warnings  # noise is not a misfit


@pytest.fixture(scope="module")
def noisy_fuzzy(tmp_path_factory):
    """data_synthetic/fuzzy_fabric rendered again from its truth with 1 % noise (the compiled functions are
    those of the clean capture's search)."""
    truth = opf.Material.load(DATA / "fuzzy_fabric" / "ground_truth.json")
    return opf.write_capture(tmp_path_factory.mktemp("noisy") / "fuzzy", truth, DATA / "fuzzy_fabric", noise=0.01,
                             seed=1)


def test_the_likely_layer_has_its_results_built_before_its_search_ends(noisy_fuzzy):
    """With noise no candidate reaches the floor: a round's first-queued layer has its results' functions built
    once its cost falls to ``likely_share`` of its parent's, while its later starts still run -- which on this
    capture happens: the chosen fuzz falls that far, never to the floor."""
    likely = SEARCH.likely_share
    floor = 0.5 * 3 * SEARCH.samples * SEARCH.significance ** 2
    # the verdict on each cost a candidate's solves report: (at the floor, likely chosen)
    assert fitting.floor_verdict(0.5 * floor, floor, True, 100.0, likely) == (True, False)
    assert fitting.floor_verdict(2.0 * floor, floor, True, 2.0 * floor / likely, likely) == (False, True)
    assert fitting.floor_verdict(2.0 * floor, floor, False, 2.0 * floor / likely, likely) == (False, False)
    assert fitting.floor_verdict(2.0 * floor, floor, True, 1.9 * floor / likely, likely) == (False, False)
    assert fitting.floor_verdict(2.0 * floor, floor, True, None, likely) == (False, False)  # a base: no parent
    assert fitting.floor_verdict(float("nan"), floor, True, 100.0, likely) == (False, False)
    r = opf.fit(noisy_fuzzy)
    assert r.candidate.label == "dielectric+fuzz"
    first = next(c for c in r.candidates if c.label == "dielectric+anisotropic+fuzz")
    parent = next(c for c in r.candidates if c.label == "dielectric+anisotropic")
    assert first.cost > floor  # never at the floor
    assert first.cost <= likely * parent.cost


def test_a_decided_round_does_not_wait_for_later_stragglers():
    """Once a candidate reaches the floor, candidates queued after it that still run are not waited for,
    while the ones queued before it are (the outcome does not depend on thread timing)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    release, started = threading.Event(), threading.Event()
    rnd = fitting.Round(2)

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
        got = fitting.gather(futures, rnd, poll=0.01)
        assert got == ["floor"]
        assert not futures[1].done()  # returned while the later straggler still runs
    finally:
        release.set()
        pool.shutdown(wait=True)
    assert futures[1].result() == "straggler (told the round is over)"


def test_halving_stops_going_on_once_a_start_is_at_the_floor():
    def trial(cost, name, converged=False):
        return fitting.Trial(fitting.Run(None, cost, converged, 0, None, 1e-3, "", None), name)

    # screened starts (their runs, named by their set-ups), sorted by cost
    runs = [trial(c, name) for c, name in ((5.0, "a"), (6.0, "b"), (7.0, "c"), (8.0, "d"), (9.0, "e"), (10.0, "f"),
                                           (11.0, "g"), (12.0, "h"))]
    ends = {"a": 3.0, "b": 0.5}  # where each start's further steps end
    went_on = []

    def go_on(t):
        went_on.append(t.setup)
        return trial(ends[t.setup], t.setup)

    def names(trials):
        return [t.setup for t in trials]

    # without a floor (or when none reaches it) the best quarter, at least two, go on, then come back sorted
    assert names(fitting.halving(runs, go_on, None)) == ["b", "a"] and went_on == ["a", "b"]
    went_on.clear()
    assert names(fitting.halving(runs, go_on, 1.0)) == ["b", "a"] and went_on == ["a", "b"]
    # once one ends at the floor the others do not go on
    went_on.clear()
    ends["a"] = 0.9
    assert names(fitting.halving(runs, go_on, 1.0)) == ["a"] and went_on == ["a"]
    # a converged start is kept as it is
    went_on.clear()
    done = [trial(2.0, "x", converged=True)] + runs[1:]
    assert names(fitting.halving(done, go_on, None)) == ["b", "x"] and went_on == ["b"]


def test_a_decided_round_waits_for_earlier_candidates():
    import threading
    from concurrent.futures import ThreadPoolExecutor

    release = threading.Event()
    rnd = fitting.Round(2)

    def earlier(seat):
        release.wait(30)
        return "earlier" if not seat.is_set() else "wrongly stopped"

    def floor_reached(seat):
        seat.set()
        release.set()  # the earlier candidate finishes only after this one reached the floor
        return "floor"

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(earlier, rnd.seat(0)), pool.submit(floor_reached, rnd.seat(1))]
        got = fitting.gather(futures, rnd, poll=0.01)
    assert got == ["earlier", "floor"]


def test_a_build_waits_beside_an_earlier_solve_only_in_a_round_that_built_nothing():
    """Round.hold_build: in a round that has built nothing (a warm process), a later candidate's build waits
    while an earlier one is solving, and is cancelled once that one reaches the floor; once the round has
    built something, builds do not wait."""
    import threading
    import time as _time

    from openpbr_fit._threads import Cancelled

    rnd = fitting.Round(2)
    solving, outcome = threading.Event(), []

    def earlier():
        rnd.begin(0)
        solving.set()
        _time.sleep(0.3)  # "solving" (not building)
        rnd.mark(0)  # reaches the floor
        rnd.end(0)

    t = threading.Thread(target=earlier)
    t.start()
    solving.wait(10)
    t0 = _time.perf_counter()
    try:
        rnd.hold_build(1)
        outcome.append("built")
    except Cancelled:
        outcome.append("cancelled")
    waited = _time.perf_counter() - t0
    t.join()
    assert outcome == ["cancelled"]
    assert waited > 0.1  # it waited for the earlier solve instead of building beside it

    cold = fitting.Round(3)
    cold.hold_build(0)  # nothing before it: builds at once, and the round is now cold
    cold.begin(0)  # ... and it is solving now
    t0 = _time.perf_counter()
    cold.hold_build(2)  # a cold round: no waiting beside the earlier solve
    assert _time.perf_counter() - t0 < 0.1
    cold.mark(0)
    with pytest.raises(Cancelled):
        cold.hold_build(1)


@pytest.fixture(scope="module")
def gray_film(tmp_path_factory):
    """A film on the gray card (0.3 µm, IOR 2.2; experiments/layer_order.py)."""
    gray = opf.Material.load(Path(__file__).parent / "data" / "openpbr_spec" / "examples" / "open_pbr_gray_card.mtlx")
    truth = {"specular_roughness": 0.3, "thin_film_weight": 1.0, "thin_film_thickness": 0.3, "thin_film_ior": 2.2}
    return opf.write_capture(tmp_path_factory.mktemp("gray_film") / "film", opf.Material({**gray.parameters, **truth}),
                             DATA / "thin_film")


def _film_recovered(r) -> None:
    assert r.parameters["thin_film_thickness"] == pytest.approx(0.3, rel=0.02)
    assert r.parameters["thin_film_ior"] == pytest.approx(2.2, rel=0.02)
    assert r.metrics["relative_rmse"] <= 2e-4


def test_a_film_on_a_dielectric_is_found_at_its_optical_thickness(gray_film):
    """Fitted without the film, the dielectric base bends its specular colour to green and its IOR to about
    2.6 to mimic it; the film's grid from those values ranked the true optical thickness 30th of 49 (on
    layer_order.py's capture), and the search took a coat and fuzz besides a film elsewhere.  From the
    start's own specular colour and IOR (``StartsConfig.film_neutral``) the grid finds it."""
    r = opf.fit(gray_film)
    assert r.candidate.label == "dielectric+thin_film", [c.label for c in r.candidates]
    _film_recovered(r)


def test_a_fixed_structure_with_a_film_takes_the_film_grid_too(gray_film):
    """From the default start with the roughness multi-start alone, the fixed structure dielectric+thin_film
    ended at 0.75 µm and IOR 4.2 (relative RMSE 2 %): like the search, it now fits the structure without the
    film first and starts the film from the grid of its optical thickness."""
    r = opf.fit(gray_film, structure="dielectric+thin_film")
    assert [c.label for c in r.candidates] == ["dielectric", "dielectric+thin_film"]
    assert r.candidate.label == "dielectric+thin_film"
    _film_recovered(r)


def test_a_narrow_metal_highlight_gets_honest_standard_errors(noisy_copper):
    """At roughness 0.02 the highlights are a few pixels and F0 trades against the roughness (and the F82
    tint, and the specular_weight that scales the metal's whole Fresnel curve): JᵀJ's correlation form has an eigenvalue of about 1e-7, which float32 cannot resolve.  A
    pseudo-inverse cut relative to the roughness's curvature (10¹¹ times a colour's) gave base_color a
    standard error of 3e-5 at an error of 0.1; and the float32 solve stopped partway along that direction.
    The errors come from the highlights' few pixels, whose residuals' variance is about 50 times the mean
    over every sample: the pooled σ²·(JᵀJ)⁻¹ put the truth 12 standard errors off, the sandwich 2."""
    truth = opf.Material.load(Path(__file__).parent / "data" / "openpbr_spec" / "examples"
                              / "open_pbr_copper.mtlx").parameters
    r = opf.fit(noisy_copper, structure="metal")
    se = np.asarray(r.std_errors["base_color"])
    assert np.all(se > 0.005), se
    assert np.all(np.abs(np.subtract(r.parameters["base_color"], truth["base_color"])) <= 3.0 * se)
    strongest = {frozenset((a.split("[")[0], b.split("[")[0])) for a, b, c in r.correlations if abs(c) > 0.99}
    # a metal fits specular_weight, which scales F82 as a whole: without grazing views it trades against F0 most
    assert frozenset(("base_color", "specular_weight")) in strongest, r.correlations
    # the float32 fit ends where a float64 fit does (its float64 polish), to a small part of its error
    r64 = opf.fit(noisy_copper, structure="metal", dtype="float64")
    np.testing.assert_allclose(r.parameters["base_color"], r64.parameters["base_color"], atol=0.05 * se.min())
    np.testing.assert_allclose(se, r64.std_errors["base_color"], rtol=0.05)


def test_covariance_cuts_unresolved_directions_independently_of_units():
    _covariance = fitting.covariance

    # two parameters 10^11 apart in curvature, correlated 0.5: both resolved, the exact inverse
    a = np.array([[1e11, 0.5 * 10 ** 5.5], [0.5 * 10 ** 5.5, 1.0]])
    cov, unresolved = _covariance(a, 1e-12)
    assert not unresolved.any()
    np.testing.assert_allclose(cov, np.linalg.inv(a), rtol=1e-9)
    # (a pseudo-inverse cut at 1e-10 of the largest eigenvalue drops the second direction: zero variance)
    assert np.linalg.pinv(a, rcond=1e-10, hermitian=True)[1, 1] < 1e-3 * np.linalg.inv(a)[1, 1]
    # an exactly degenerate pair (two equal columns) beside a resolved parameter: only the pair is flagged
    j = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 1.0], [0.5, 0.5, 3.0], [1.0, 1.0, -1.0]])
    cov, unresolved = _covariance(j.T @ j, 1e-12)
    assert list(unresolved) == [True, True, False]
    assert np.all(np.isfinite(cov))
