"""Safe by default: the compile cache is trusted or not used, every output is complete or absent, and bad
input or a hostile set-up gives one line and exit 2 (130 for an interrupt), never a traceback, a partial
output or a result made of garbage."""

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import OpenImageIO as oiio

import openpbr_fit as opf
from openpbr_fit import _aot, _cache
from openpbr_fit._cli import main
from tests._scenes import sphere_scene, write_scene

PLASTIC = {"base_color": (0.7, 0.12, 0.08), "specular_roughness": 0.25, "specular_ior": 1.5}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene"), sphere_scene())


@pytest.fixture(scope="module")
def plastic(tmp_path_factory, scene):
    out = tmp_path_factory.mktemp("cap") / "plastic"
    opf.write_capture(out, opf.Material(PLASTIC), scene)
    return out


def _copy(capture: Path, tmp_path: Path, name="cap") -> Path:
    out = tmp_path / name
    shutil.copytree(capture, out)
    return out


def _edit(capture: Path, change) -> None:
    doc = json.loads((capture / "capture.json").read_text())
    change(doc)
    (capture / "capture.json").write_text(json.dumps(doc))


def _write_image(path: Path, array: np.ndarray, fmt="float") -> None:
    h, w, c = array.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, c, fmt))
    out.write_image(np.ascontiguousarray(array.astype(np.float32 if fmt == "float" else np.uint8)))
    out.close()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("openpbr-fit: error: "), err
    return lines[0]


def _listing(folder: Path):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _unwritable_folder(tmp_path: Path) -> Path:
    """A folder this process cannot create files in (root ignores permissions: /proc refuses everyone)."""
    if os.geteuid() == 0:
        return Path("/proc")
    folder = tmp_path / "readonly"
    folder.mkdir()
    folder.chmod(0o500)
    return folder


# ------------------------------------------------------------------------------------------ the cache

def _solve(a, scale):
    return {"x": (a @ a.T) * scale, "note": "kept"}


@pytest.fixture
def store(tmp_path):
    folder = _aot.folder()
    assert _aot.enable(tmp_path / "exe") is not None
    yield tmp_path / "exe"
    if folder is None:
        _aot.disable()
    else:
        _aot.enable(folder)


class _Plant:
    """Unpickling this creates ``marker``: what a planted entry would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_planted_entry_is_never_executed(store, tmp_path):
    a = np.eye(3, dtype=np.float32)
    _aot.CachedJit(_solve)(a, 2.0)
    (entry,) = store.glob("*.exe")
    key = entry.stem
    marker = tmp_path / "planted-code-ran"
    key_secret = (store / "secret").read_bytes()
    forged = [
        pickle.dumps((_Plant(marker), 1, None)),  # the old format: a bare pickle
        _cache.encode(b"x" * 32, key, 1, _Plant(marker), b""),  # the format, but not this cache's secret
        _cache.encode(key_secret, key, 1, _Plant(marker), b""),  # even with the secret: os.system is not allowed
    ]
    for data in forged:
        entry.write_bytes(data)
        entry.chmod(0o600)
        with pytest.warns(opf.CacheWarning, match="refused and removed"):
            _cache._SAID.clear()
            out = _aot.CachedJit(_solve)(a, 2.0)
        assert not marker.exists()
        np.testing.assert_allclose(np.asarray(out["x"]), 2.0 * np.eye(3))
        assert entry.read_bytes().startswith(_cache.MAGIC)  # rebuilt and stored again
    with pytest.raises(_cache.Refused, match=r"would import \w+\.system"):
        _cache._allowed_globals(pickle.dumps(_Plant(marker)), ("jax",))
    assert not marker.exists()


def test_an_entry_swapped_for_another_key_is_refused_and_rebuilt(store):
    a = np.arange(9, dtype=np.float32).reshape(3, 3)
    f = _aot.CachedJit(_solve)
    f(a, 1.0)
    first = set(store.glob("*.exe"))
    f(a, 3.0)
    (second,) = set(store.glob("*.exe")) - first
    (one,) = first
    shutil.copyfile(one, second)  # the entry for scale 1 under the key of scale 3
    _cache._SAID.clear()
    with pytest.warns(opf.CacheWarning, match="stored under another key"):
        out = _aot.CachedJit(_solve)(a, 3.0)
    np.testing.assert_allclose(np.asarray(out["x"]), 3.0 * (a @ a.T), rtol=1e-6)
    assert second.read_bytes() != one.read_bytes()  # replaced by a build of its own key


def test_a_folder_or_file_others_can_write_is_not_used(tmp_path, store):
    open_folder = tmp_path / "shared"
    open_folder.mkdir()
    open_folder.chmod(0o777)
    _cache._SAID.clear()
    with pytest.warns(opf.CacheWarning, match="writable by group or others"):
        assert _aot.enable(open_folder) is None
    assert _aot.folder() is None
    assert _aot.enable(store) == store
    f = _aot.CachedJit(_solve)
    f(np.eye(2, dtype=np.float32), 1.0)
    (entry,) = store.glob("*.exe")
    entry.chmod(0o666)
    _cache._SAID.clear()
    with pytest.warns(opf.CacheWarning, match="writable by group or others"):
        _aot.CachedJit(_solve)(np.eye(2, dtype=np.float32), 1.0)
    assert entry.stat().st_mode & 0o077 == 0  # the refused entry was replaced by a private one


def test_the_cache_folder_is_made_private_and_can_be_moved_or_turned_off(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENPBR_FIT_CACHE_DIR", str(tmp_path / "moved" / "cache"))
    assert _cache.default_folder() == tmp_path / "moved" / "cache"
    made = _cache.private_folder(_cache.default_folder() / "executables")
    for p in (made, made.parent, tmp_path / "moved"):
        assert p.stat().st_mode & 0o777 == 0o700, p
    assert _cache.trusted(made) is None
    monkeypatch.setenv("OPENPBR_FIT_NO_CACHE", "1")
    assert _cache.cache_disabled_by_environment()
    monkeypatch.setenv("OPENPBR_FIT_NO_CACHE", "0")
    assert not _cache.cache_disabled_by_environment()


LOCK_SCRIPT = textwrap.dedent("""
    import sys, time
    import numpy as np
    from openpbr_fit import _aot

    traced = []

    def slow(a):
        traced.append(1)
        time.sleep(3.0)  # (while tracing: the other process arrives meanwhile)
        return a * 2.0

    _aot.enable(sys.argv[1])
    out = _aot.cached_jit(slow)(np.ones(3, np.float32))
    assert float(out[0]) == 2.0
    print("traced", len(traced))
""")


def test_two_cold_processes_compile_an_entry_once(tmp_path):
    script = tmp_path / "lock.py"
    script.write_text(LOCK_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path / "exe")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    traced = [int(o.split()[-1]) for o, _ in outs]
    assert sorted(traced) == [0, 1], outs  # the second waited for the first one's compile and loaded it
    assert not list((tmp_path / "exe").glob("*.lock"))


# ------------------------------------------------------------------------------------------ outputs

def test_an_unwritable_report_folder_fails_before_the_fit_and_leaves_nothing(plastic, tmp_path, capsys):
    out = tmp_path / "m.json"
    report = _unwritable_folder(tmp_path) / "report"
    assert main(["fit", str(plastic), "-o", str(out), "--report", str(report), "--no-cache"]) == 2
    line = _one_error_line(capsys)
    assert "--report" in line and "cannot write" in line
    assert list(tmp_path.iterdir()) == []  # nothing staged is left either


def test_outputs_are_checked_before_the_fit(plastic, tmp_path, capsys):
    out = tmp_path / "m.json"
    (tmp_path / "folder.json").mkdir()
    cases = [
        (["-o", str(tmp_path / "missing" / "m.json")], "does not exist; create it first"),
        (["-o", str(tmp_path / "folder.json")], "is a folder; expected a file name"),
        (["-o", str(out), "--mtlx", str(out.with_suffix(".mtlx")), "--report", str(out)], "same path"),
    ]
    for options, message in cases:
        # one line and nothing else: a fit that had begun would have printed its progress lines
        assert main(["fit", str(plastic), "--no-cache"] + options) == 2, options
        assert message in _one_error_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.json"]


def test_a_late_failure_leaves_no_output(plastic, tmp_path, capsys, monkeypatch):
    from openpbr_fit import _report

    def broken(result, folder):
        (Path(folder) / "image_000.png").write_bytes(b"half")
        raise OSError(28, "No space left on device", str(Path(folder) / "image_001.png"))

    monkeypatch.setattr(_report, "write_report", broken)
    out, mtlx, report = tmp_path / "m.json", tmp_path / "m.mtlx", tmp_path / "report"
    assert main(["fit", str(plastic), "-o", str(out), "--mtlx", str(mtlx), "--report", str(report),
                 "--structure", "dielectric", "--no-cache", "--quiet"]) == 2
    assert "No space left on device" in _one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []  # the JSON and .mtlx, complete by then, were not moved into place


def test_force_replaces_only_what_the_command_writes(plastic, tmp_path, capsys, monkeypatch):
    home = tmp_path / "home"  # a home folder that is also a capture folder: only the home rule protects it
    shutil.copytree(plastic, home)
    monkeypatch.setenv("HOME", str(home))
    mat = tmp_path / "m.json"
    opf.Material(PLASTIC).save(mat)
    others = tmp_path / "photos"
    others.mkdir()
    (others / "holiday.jpg").write_bytes(b"precious")
    before = _listing(tmp_path)
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        cases = [
            (["render", str(mat), "--like", str(plastic), "-o", str(others), "--force"], "holds other files"),
            (["render", str(mat), "--like", str(plastic), "-o", ".", "--force"], "not '.' or '..'"),
            (["render", str(mat), "--like", str(plastic), "-o", "..", "--force"], "not '.' or '..'"),
            (["render", str(mat), "--like", str(plastic), "-o", str(plastic), "--force"], "an input"),
            (["render", str(mat), "--like", str(plastic), "-o", str(plastic.parent), "--force"], "holds an input"),
            (["render", str(mat), "--like", str(plastic), "-o", str(home), "--force"], "is the home folder"),
            (["fit", str(plastic), "-o", str(plastic / "capture.json"), "--force", "--no-cache"], "an input"),
            (["fit", str(plastic), "-o", str(tmp_path / "f.json"), "--report", str(others), "--force", "--no-cache"],
             "holds other files"),
            (["convert", str(mat), str(mat), "--force"], "an input"),
        ]
        for args, message in cases:
            assert main(args) == 2, args
            assert message in _one_error_line(capsys), args
    finally:
        os.chdir(cwd)
    assert _listing(tmp_path) == before and (others / "holiday.jpg").read_bytes() == b"precious"
    assert (plastic / "capture.json").is_file() and len(list((plastic / "images").iterdir())) == 8
    # what the command writes is replaced: a capture folder, and a report folder only with --force
    again = tmp_path / "again"
    assert main(["render", str(mat), "--like", str(plastic), "-o", str(again)]) == 0
    assert main(["render", str(mat), "--like", str(plastic), "-o", str(again), "--force", "--noise", "0.01"]) == 0
    assert json.loads((again / "capture.json").read_text())["images"][0]["file"] == "images/000.exr"
    report = tmp_path / "report"
    report.mkdir()
    (report / "report.json").write_text("{}")
    capsys.readouterr()
    assert main(["fit", str(plastic), "-o", str(tmp_path / "f.json"), "--report", str(report), "--no-cache"]) == 2
    assert "--force" in _one_error_line(capsys)


def test_an_interrupt_exits_130_and_leaves_nothing(plastic, tmp_path):
    out = tmp_path / "m.json"
    proc = subprocess.Popen([sys.executable, "-m", "openpbr_fit", "fit", str(plastic), "-o", str(out),
                             "--mtlx", str(tmp_path / "m.mtlx"), "--report", str(tmp_path / "r"), "--no-cache"],
                            stderr=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
    lines = []
    for line in proc.stderr:  # a progress line: the fit has started
        lines.append(line)
        if line.startswith("["):
            break
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=120) == 130, lines + [rest]
    assert "interrupted; nothing was written" in rest and "Traceback" not in rest
    assert list(tmp_path.iterdir()) == []  # nothing staged is left either


def test_an_interrupt_python_ignored_still_leaves_nothing(plastic, tmp_path, monkeypatch, capsys):
    """An interrupt that lands in a garbage-collector callback (JAX runs one on every collection) raises
    nowhere: Python ignores it.  The command's record of it stops the fit at its next progress line and
    before any output is committed (a fit interrupted 2 s in had run to its end and written its outputs)."""
    from openpbr_fit import _cli

    monkeypatch.setattr(_cli, "_SIGNALLED", [signal.SIGINT])  # received, its KeyboardInterrupt ignored
    out = tmp_path / "out"
    out.mkdir()
    assert main(["fit", str(plastic), "-o", str(out / "m.json"), "--mtlx", str(out / "m.mtlx")]) == 130
    assert "interrupted; nothing was written" in capsys.readouterr().err
    assert list(out.iterdir()) == []


# ------------------------------------------------------------------------------------------ bad input

def test_failures_become_one_line_and_exit_2(plastic, tmp_path, capsys):
    deep = _copy(plastic, tmp_path, "deep")
    (deep / "capture.json").write_text("[" * 200000 + "]" * 200000)
    huge = _copy(plastic, tmp_path, "huge")
    _edit(huge, lambda d: d["camera"].update(width=20000, height=20000))
    large = _copy(plastic, tmp_path, "large")  # within the caps, but not the images' size
    _edit(large, lambda d: d["camera"].update(width=10000, height=10000))
    mtlx = tmp_path / "typed.mtlx"
    mtlx.write_text('<?xml version="1.0"?>\n<materialx version="1.39"><open_pbr_surface name="s" '
                    'type="surfaceshader"><input name="base_color" type="float" value="0.5" />'
                    '</open_pbr_surface></materialx>')
    nan_mtlx = tmp_path / "nan.mtlx"
    nan_mtlx.write_text(mtlx.read_text().replace('type="float" value="0.5"', 'type="color3" value="nan,0,0"'))
    out = str(tmp_path / "m.json")
    cases = [
        (["fit", str(deep), "-o", out], "nested more than 64 levels deep"),
        (["fit", str(huge), "-o", out], "20000 x 20000 pixels; expected at most"),
        (["fit", str(large), "-o", out], "image is 24x24; expected 10000x10000"),
        (["fit", str(plastic), "-o", out, "--init", str(mtlx)], "has type 'float'; expected 'color3'"),
        (["convert", str(nan_mtlx), out], "'nan,0,0', which is not a color3 of finite numbers"),
        (["fit", str(plastic), "-o", out, "--max-samples", "0"], None),
        (["fit", str(plastic), "-o", out, "--max-steps", "-3"], None),
    ]
    for args, message in cases:
        if message is None:  # argparse's own usage error: exit 2 naming the option
            with pytest.raises(SystemExit) as info:
                main(args + ["--no-cache"])
            assert info.value.code == 2
            err = capsys.readouterr().err
            assert args[-2] in err and "expected a positive integer" in err
            continue
        assert main(args + (["--no-cache"] if args[0] == "fit" else [])) == 2, args
        assert message in _one_error_line(capsys), args
    assert not (tmp_path / "m.json").exists()
    with pytest.raises(ValueError, match="max_steps"):
        opf.fit(plastic, max_steps=0)


def _garbage(plastic, tmp_path, name, fill=None, change=None):
    cap = _copy(plastic, tmp_path, name)
    if fill is not None:
        for img in sorted((cap / "images").iterdir()):
            buf = oiio.ImageBuf(str(img))
            data = np.asarray(buf.get_pixels(oiio.FLOAT))
            img.unlink()
            _write_image(img, fill(data))
    if change is not None:
        _edit(cap, change)
    return cap


def _bright(doc):
    for entry in doc["images"]:
        entry["exposure"] = 1e20
        for light in entry["lights"]:
            light["illuminance"] = [1e20] * 3


def test_captures_that_hold_no_measurement_fail_before_the_solve(plastic, tmp_path, capsys):
    cases = [
        (_garbage(plastic, tmp_path, "negative", fill=lambda d: -np.abs(d) - 0.01), "are negative"),
        (_garbage(plastic, tmp_path, "black", fill=lambda d: np.zeros_like(d)), "no lit pixel has a positive value"),
        (_garbage(plastic, tmp_path, "overflow", change=_bright), "overflow float32"),
    ]
    for cap, message in cases:
        assert main(["fit", str(cap), "-o", str(tmp_path / "m.json"), "--no-cache"]) == 2
        assert message in _one_error_line(capsys), cap  # (one line: not even a progress line, no solve began)
    assert not (tmp_path / "m.json").exists()
    # a small negative share (noise around a black level) is kept and reported
    noisy = _garbage(plastic, tmp_path, "some_negative", fill=lambda d: np.where(
        np.arange(d.size).reshape(d.shape) % 50 == 0, -0.001, d))
    with pytest.warns(opf.CaptureWarning, match=r"% of the used pixel values are negative"):
        opf.load_capture(noisy)


def test_tables_that_hold_no_measurement_are_refused(tmp_path, capsys):
    rng = np.random.default_rng(0)
    wi = rng.normal(size=(200, 3))
    wi[:, 2] = np.abs(wi[:, 2]) + 0.1
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo = wi * [-1, -1, 1]
    value = np.full((200, 3), 0.2)
    cases = [
        ("negative.npz", dict(wi=wi, wo=wo, value=-value), "are negative"),
        ("below.npz", dict(wi=wi * [1, 1, -1], wo=wo, value=value), "at or below the horizon"),
        ("objects.npz", dict(wi=wi, wo=wo, value=np.array([object()] * 600).reshape(200, 3)),
         "without unpickling"),
    ]
    for name, arrays, message in cases:
        np.savez(tmp_path / name, **arrays)
        assert main(["fit", str(tmp_path / name), "-o", str(tmp_path / "m.json"), "--no-cache"]) == 2
        line = _one_error_line(capsys)
        assert message in line and name in line
    latin = tmp_path / "latin.csv"
    latin.write_bytes("# mesure à 20 °C\nwi_x,wi_y,wi_z,wo_x,wo_y,wo_z,r,g,b\n".encode("latin-1"))
    merl = tmp_path / "short.binary"
    merl.write_bytes(b"\x5a\x00\x00")
    for path, message in ((latin, "line 1: not UTF-8 text"), (merl, "file has 3 bytes")):
        assert main(["fit", str(path), "-o", str(tmp_path / "m.json"), "--no-cache"]) == 2
        line = _one_error_line(capsys)
        assert message in line and path.name in line
    # some rows below the horizon are dropped and counted, not fitted
    mixed = np.concatenate([wi[:150], wi[150:] * [1, 1, -1]])
    np.savez(tmp_path / "mixed.npz", wi=mixed, wo=wo, value=value)
    with pytest.warns(opf.CaptureWarning, match="50 of 200 rows"):
        s = opf.load_table(tmp_path / "mixed.npz")
    assert len(s) == 150 and s.dropped.below_horizon == 50


def test_paths_stay_inside_the_capture_folder(plastic, tmp_path, capsys):
    outside = tmp_path / "elsewhere.exr"
    shutil.copyfile(plastic / "images" / "000.exr", outside)
    linked = _copy(plastic, tmp_path, "linked")
    (linked / "images" / "000.exr").unlink()
    (linked / "images" / "000.exr").symlink_to(outside)
    cases = [
        (_garbage(plastic, tmp_path, "absolute", change=lambda d: d["images"][0].update(file=str(outside))),
         "is an absolute path"),
        (_garbage(plastic, tmp_path, "dotdot", change=lambda d: d["images"][0].update(file="../elsewhere.exr")),
         "outside the capture folder"),
        (linked, f"points to {outside}, outside the capture folder"),
        (_garbage(plastic, tmp_path, "nul", change=lambda d: d["images"][0].update(file="images/0\x000.exr")),
         "expected an image path relative to the capture folder"),
    ]
    for cap, message in cases:
        assert main(["fit", str(cap), "-o", str(tmp_path / "m.json"), "--no-cache"]) == 2
        line = _one_error_line(capsys)
        assert message in line and "images[0].file" in line
    # a .mtlx reads includes from its own folder only
    (tmp_path / "lib.mtlx").write_text('<?xml version="1.0"?>\n<materialx version="1.39"><open_pbr_surface '
                                       'name="s" type="surfaceshader"><input name="base_weight" type="float" '
                                       'value="0.3" /></open_pbr_surface></materialx>')
    sub = tmp_path / "sub"
    sub.mkdir()
    include = ('<?xml version="1.0"?>\n<materialx version="1.39" xmlns:xi="http://www.w3.org/2001/XInclude">'
               '<xi:include href="{}" /></materialx>')
    (sub / "outer.mtlx").write_text(include.format("../lib.mtlx"))
    with pytest.raises(opf.MaterialFileError, match="outside the document's folder"):
        opf.Material.load(sub / "outer.mtlx")
    shutil.copyfile(tmp_path / "lib.mtlx", sub / "lib.mtlx")
    (sub / "inner.mtlx").write_text(include.format("lib.mtlx"))
    assert opf.Material.load(sub / "inner.mtlx").parameters["base_weight"] == pytest.approx(0.3)


def test_capture_json_errors_name_their_place(plastic, tmp_path):
    cap = _copy(plastic, tmp_path)
    text = json.dumps(json.loads((cap / "capture.json").read_text()), indent=1)
    (cap / "capture.json").write_text(text.replace('"exposure": 1.0', '"exposure": NaN', 1))
    line = text[:text.index('"exposure": 1.0')].count("\n") + 1
    with pytest.raises(opf.CaptureError, match=rf"NaN at line {line}, column \d+ is not valid JSON"):
        opf.load_capture(cap)
