"""Material JSON (strict) and MaterialX (lenient) I/O, the convert command, atomic writes."""

import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit import Material, MaterialFileError, MaterialWarning, ParameterError, PARAMETERS
from openpbr_fit import validate_mtlx_string
from openpbr_fit._cli import main

EXAMPLES = sorted((Path(__file__).parent / "data" / "openpbr_spec" / "examples").glob("*.mtlx"))


def _doc(**params):
    return {"format": "openpbr-material", "version": 1, "openpbr_version": "1.1", "color_space": "lin_ap1",
            "parameters": params}


def _write(tmp_path, doc, name="m.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return p


def test_json_round_trip_writes_every_parameter(tmp_path):
    m = Material({"base_color": (0.1, 0.2, 0.3), "coat_weight": 0.5, "geometry_thin_walled": True})
    p = m.save(tmp_path / "a.json")
    doc = json.loads(p.read_text())
    assert doc["format"] == "openpbr-material" and doc["version"] == 1 and doc["color_space"] == "lin_ap1"
    assert list(doc["parameters"]) == [n for n, s in PARAMETERS.items() if s.type != "vector3"]
    assert Material.load(p) == m
    assert Material.load(p).parameters["base_color"] == (0.1, 0.2, 0.3)


def test_partial_json_takes_defaults(tmp_path):
    m = Material.load(_write(tmp_path, _doc(base_metalness=1.0)))
    assert m.parameters["base_metalness"] == 1.0
    assert m.parameters["specular_ior"] == 1.5 and m.parameters["base_color"] == (0.8, 0.8, 0.8)


@pytest.mark.parametrize(
    "params, match",
    [
        ({"base_colour": [0.5, 0.5, 0.5]}, r"unknown parameter 'base_colour'"),
        ({"base_color": 0.5}, r"base_color \(color3, range \[0, 1\]\^3\) must be a list of 3"),
        ({"base_color": [0.5, 0.5]}, r"base_color .* must be a list of 3"),
        ({"base_weight": "1"}, r"base_weight \(float, range \[0, 1\]\) must be a number"),
        ({"base_weight": True}, r"base_weight .* must be a number"),
        ({"geometry_thin_walled": 1}, r"geometry_thin_walled .* must be true or false"),
        ({"specular_roughness": 1.5}, r"specular_roughness .* = 1.5 is outside its range \[0, 1\]"),
        ({"specular_ior": 0.0}, r"specular_ior .* outside its range \(0, inf\)"),
        ({"coat_color": [0.5, -0.1, 0.5]}, r"coat_color .* channel 1 = -0.1 is outside its range \[0, 1\]\^3"),
        ({"geometry_normal": [0, 0, 1]}, r"geometry_normal is a geometry vector3 input"),
    ],
)
def test_strict_json_errors_name_the_parameter_and_range(tmp_path, params, match):
    p = _write(tmp_path, json.dumps(_doc(**params)))
    with pytest.raises(ParameterError, match=match) as info:
        Material.load(p)
    assert isinstance(info.value, ValueError)
    assert str(p) in str(info.value)


def test_non_finite_values_are_refused_by_name():
    with pytest.raises(ParameterError, match=r"emission_luminance .* is not finite"):
        Material({"emission_luminance": float("nan")})


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", r"not valid JSON"),
        (json.dumps({**_doc(), "format": "openpbr-capture"}), r"'format' must be 'openpbr-material'"),
        (json.dumps({**_doc(), "version": 2}), r"'version' must be 1"),
        (json.dumps({**_doc(), "color_space": "srgb_texture"}), r"'color_space' is 'srgb_texture'.*lin_ap1"),
        (json.dumps({**_doc(), "extra": 1}), r"unknown key\(s\) extra"),
        ("[1, 2]", r"must hold a JSON object"),
        # NaN is no JSON: the reader says where it stands
        ('{"format": "openpbr-material", "version": 1,\n "parameters": {"emission_luminance": NaN}}',
         r"NaN at line 2, column 39 is not valid JSON"),
        (json.dumps({**_doc(), "version": True}), r"'version' must be 1, got True"),  # (True == 1 in Python)
        (json.dumps({**_doc(), "fit": [1]}), r"'fit' must be an object"),
        (json.dumps({**_doc(), "name": {"a": 1}}), r"'name' must be a string"),
        ("[" * 200000 + "]" * 200000, r"nested more than 64 levels deep at line 1, column 65"),
    ],
)
def test_broken_files_name_the_file(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(MaterialFileError, match=match) as info:
        Material.load(p)
    assert str(p) in str(info.value)


def test_a_file_that_is_not_utf8_is_named(tmp_path):
    p = tmp_path / "m.json"
    p.write_bytes(json.dumps(_doc(base_weight=0.5)).replace("material", "mat\xe9rial").encode("latin-1"))
    with pytest.raises(MaterialFileError, match=r"m.json: not UTF-8 text \(byte \d+: b'\\xe9'\)"):
        Material.load(p)


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(MaterialFileError, match=r"\.txt"):
        Material.load(tmp_path / "m.txt")
    with pytest.raises(MaterialFileError, match="cannot read"):
        Material.load(tmp_path / "missing.json")


def test_mtlx_written_document_validates_and_round_trips(tmp_path):
    m = Material({"base_color": (0.9, 0.5, 0.1), "coat_weight": 1.0, "coat_ior": 1.45, "fuzz_weight": 0.25,
                  "geometry_thin_walled": True}, name="My paint")
    p = m.save(tmp_path / "paint.mtlx")
    text = p.read_text()
    ok, message = validate_mtlx_string(text)
    assert ok, message
    assert text.count("<open_pbr_surface ") == 1 and text.count("<surfacematerial ") == 1
    back = Material.load(p)
    assert back == m


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_every_specification_example_loads(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = Material.load(path)
    for name, v in m.parameters.items():
        spec = PARAMETERS[name]
        if spec.type == "float":
            assert spec.contains(v), (name, v)
        elif spec.type == "color3":
            assert all(spec.contains(c) for c in v), (name, v)
    for w in caught:
        assert issubclass(w.category, MaterialWarning)
        assert "clamped" in str(w.message)


def test_all_83_examples_are_present():
    assert len(EXAMPLES) == 83


def test_gold_clamps_with_a_warning_that_names_the_value():
    gold = next(p for p in EXAMPLES if p.stem == "open_pbr_gold")
    with pytest.warns(MaterialWarning, match=r"specular_color = \(0.987, 1.013, 0.997\).*clamped to \(0.987, 1, 0.997\)"):
        m = Material.load(gold)
    assert m.parameters["specular_color"] == (0.987, 1.0, 0.997)
    assert m.parameters["base_metalness"] == 1.0 and m.parameters["specular_roughness"] == 0.02


def test_mtlx_connected_and_unknown_inputs_are_skipped_with_warnings(tmp_path):
    text = """<?xml version="1.0"?>
<materialx version="1.39" colorspace="acescg">
  <image name="tex" type="color3"><input name="file" type="filename" value="x.png" /></image>
  <open_pbr_surface name="sh" type="surfaceshader">
    <input name="base_color" type="color3" nodename="tex" />
    <input name="specular_roughness" type="float" value="0.25" />
  </open_pbr_surface>
  <surfacematerial name="M" type="material"><input name="surfaceshader" type="surfaceshader" nodename="sh" /></surfacematerial>
</materialx>"""
    p = tmp_path / "t.mtlx"
    p.write_text(text)
    with pytest.warns(MaterialWarning, match="base_color.*connected"):
        m = Material.load(p)
    assert m.parameters["base_color"] == (0.8, 0.8, 0.8) and m.parameters["specular_roughness"] == 0.25


def test_mtlx_rec709_colours_are_converted_to_acescg(tmp_path):
    text = """<?xml version="1.0"?>
<materialx version="1.39" colorspace="lin_rec709">
  <open_pbr_surface name="sh" type="surfaceshader"><input name="base_color" type="color3" value="1, 0, 0" /></open_pbr_surface>
</materialx>"""
    p = tmp_path / "r.mtlx"
    p.write_text(text)
    import colour
    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["sRGB"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    got = Material.load(p).parameters["base_color"]
    assert got == pytest.approx(tuple(m[:, 0]), abs=1e-6)
    assert got[1] > 0.01  # really converted, not passed through


def test_save_is_atomic_and_never_overwrites_without_permission(tmp_path):
    p = tmp_path / "keep.json"
    p.write_text("precious")
    with pytest.raises(FileExistsError):
        Material().save(p)
    assert p.read_text() == "precious"
    Material({"base_weight": 0.5}).save(p, overwrite=True)
    assert Material.load(p).parameters["base_weight"] == 0.5
    assert [f.name for f in tmp_path.iterdir()] == ["keep.json"]  # no temporary left behind


def test_material_is_a_pytree():
    m = Material({"base_color": (0.2, 0.3, 0.4), "geometry_thin_walled": True})
    leaves, tree = jax.tree_util.tree_flatten(m)
    assert all(not isinstance(x, bool) for x in leaves)
    doubled = jax.tree_util.tree_map(lambda x: jnp.asarray(x) * 0.5, m)
    assert float(doubled.parameters["base_weight"]) == 0.5
    assert doubled.parameters["geometry_thin_walled"] is True
    assert "base_color=(0.2, 0.3, 0.4)" in repr(m)


def test_convert_command_both_ways(tmp_path, capsys):
    gold = next(p for p in EXAMPLES if p.stem == "open_pbr_gold")
    out_json = tmp_path / "gold.json"
    assert main(["convert", str(gold), str(out_json)]) == 0
    assert "clamped" in capsys.readouterr().err
    out_mtlx = tmp_path / "gold.mtlx"
    assert main(["convert", str(out_json), str(out_mtlx)]) == 0
    assert Material.load(out_mtlx) == Material.load(out_json)
    assert main(["convert", str(out_json), str(out_mtlx)]) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err
    assert main(["convert", str(out_json), str(out_mtlx), "--force"]) == 0


def test_stored_colour_matrix_is_colour_sciences():
    """data/colour_matrices.json (read at run time) holds what colour-science computes, and the runtime path
    does not import colour-science."""

    from openpbr_fit import _colour

    np.testing.assert_allclose(_colour.matrix_to_acescg("lin_rec709"), _colour.compute_rec709_to_acescg(),
                               rtol=0, atol=1e-15)
    code = ("import sys, openpbr_fit._colour as c; c.matrix_to_acescg('srgb_texture'); "
            "print('colour' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_outputs_get_the_umask_or_the_replaced_files_permissions(tmp_path):
    """An atomic write goes through a private temporary (0600); the output itself gets what ``open`` would
    give under the umask, or keeps the mode of the file it replaces."""
    import stat

    old = os.umask(0o022)
    try:
        fresh = tmp_path / "fresh.json"
        Material().save(fresh)
        assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o644
        kept = tmp_path / "kept.json"
        kept.write_text("x")
        os.chmod(kept, 0o640)
        Material().save(kept, overwrite=True)
        assert stat.S_IMODE(os.stat(kept).st_mode) == 0o640
        assert Material.load(kept).parameters["base_weight"] == Material().parameters["base_weight"]
    finally:
        os.umask(old)


def test_command_exits_with_the_status_after_its_output_and_threads(tmp_path):
    """``openpbr-fit`` ends with os._exit (no interpreter teardown): its buffered output must still reach a
    pipe, its exit status stay main's, and a non-daemon thread (a candidate still compiling) be waited for."""
    marker = tmp_path / "thread_done"
    code = textwrap.dedent(f"""
        import threading, time
        from openpbr_fit import _cli
        original = _cli.main
        def main(argv=None):
            def late():
                time.sleep(0.5)
                open({str(marker)!r}, "w").write("done")
            threading.Thread(target=late).start()
            return original(argv)
        _cli.main = main
        _cli.run()
    """)
    # stdout block-buffered into the pipe; the cache in tmp_path
    env = dict({k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}, XDG_CACHE_HOME=str(tmp_path))
    ok = subprocess.run([sys.executable, "-c", code, "params"], capture_output=True, text=True, env=env, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    names = list(PARAMETERS)
    assert names[0] in ok.stdout and names[-1] in ok.stdout  # the whole table
    assert marker.read_text() == "done"
    bad = subprocess.run([sys.executable, "-m", "openpbr_fit", "fit", str(tmp_path / "missing"), "-o",
                          str(tmp_path / "m.json"), "--no-cache"], capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "missing" in bad.stderr and not (tmp_path / "m.json").exists()
