"""The on-disk store of compiled functions (openpbr_fit._aot): hits skip tracing, keys separate what
differs, damaged entries are rebuilt, and an executable loaded into a fresh process runs (LAPACK)."""

import contextlib
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit import _aot, _cache, _threads

TRACES = []


def _solve(a, b, scale):
    TRACES.append(scale)
    m = a @ a.T + jnp.eye(a.shape[0], dtype=a.dtype)
    return {"x": jnp.linalg.solve(m, b) * scale, "note": "kept"}


@pytest.fixture
def store(tmp_path):
    folder = _aot.folder()
    _aot.enable(tmp_path / "exe")
    yield tmp_path / "exe"
    if folder is None:
        _aot.disable()
    else:
        _aot.enable(folder)


def _expected(a, b, scale):
    m = a @ a.T + np.eye(a.shape[0])
    return np.linalg.solve(m, b) * scale


def test_store_and_load_without_tracing(store):
    a = np.random.default_rng(1).normal(size=(4, 4)).astype(np.float32)
    b = np.arange(4, dtype=np.float32)
    TRACES.clear()
    first = _aot.CachedJit(_solve)(a, b, 2.0)
    assert TRACES == [2.0]
    assert len(list(store.glob("*.exe"))) == 1
    again = _aot.CachedJit(_solve)(a, b, 2.0)  # a new wrapper: nothing in memory, loaded from disk
    assert TRACES == [2.0]
    assert again["note"] == "kept"
    np.testing.assert_allclose(np.asarray(again["x"]), np.asarray(first["x"]), rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(first["x"]), _expected(a, b, 2.0), rtol=1e-4)


def test_keys_separate_static_values_shapes_and_dtypes(store):
    a = np.eye(3, dtype=np.float32)
    b = np.ones(3, dtype=np.float32)
    f = _aot.CachedJit(_solve)
    TRACES.clear()
    f(a, b, 1.0)
    f(a, b, 3.0)  # another static value
    f(np.eye(2, dtype=np.float32), b[:2], 1.0)  # another shape
    with jax.enable_x64(True):
        f(a.astype(np.float64), b.astype(np.float64), 1.0)  # another dtype
    assert len(TRACES) == 4
    assert len(list(store.glob("*.exe"))) == 4
    np.testing.assert_allclose(np.asarray(f(a, b, 3.0)["x"]), _expected(a, b, 3.0), rtol=1e-5)
    assert len(TRACES) == 4


def test_damaged_entry_is_rebuilt(store):
    a = np.eye(3, dtype=np.float32)
    b = np.ones(3, dtype=np.float32)
    TRACES.clear()
    _aot.CachedJit(_solve)(a, b, 1.0)
    (entry,) = store.glob("*.exe")
    entry.write_bytes(b"not an executable")
    with pytest.warns(_cache.CacheWarning, match="refused and removed: not an entry of this format"):
        out = _aot.CachedJit(_solve)(a, b, 1.0)
    assert len(TRACES) == 2
    np.testing.assert_allclose(np.asarray(out["x"]), _expected(a, b, 1.0), rtol=1e-5)
    assert entry.read_bytes() != b"not an executable"
    assert not list(store.glob("*.tmp"))


def test_unfaithful_static_argument_is_not_stored(store):
    calls = []

    def apply(fn, x):
        calls.append(1)
        return fn(x)

    f = _aot.CachedJit(apply)
    out = f(lambda x: x * 2.0, jnp.ones(2))  # a lambda's repr holds its address
    np.testing.assert_allclose(np.asarray(out), 2.0)
    assert not list(store.glob("*.exe"))


def test_disabled_store_writes_nothing(tmp_path):
    folder = _aot.folder()
    _aot.enable(tmp_path / "exe")
    _aot.disable()
    try:
        out = _aot.CachedJit(_solve)(np.eye(2, dtype=np.float32), np.ones(2, np.float32), 1.0)
        np.testing.assert_allclose(np.asarray(out["x"]), 0.5, rtol=1e-6)
        assert _aot.folder() is None and not list((tmp_path / "exe").iterdir())
    finally:
        if folder is not None:
            _aot.enable(folder)


SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    import jax.numpy as jnp
    from openpbr_fit import _aot

    traced = []

    def step(a, b):
        traced.append(1)
        m = a @ a.T + jnp.eye(a.shape[0], dtype=a.dtype)
        u, s, vt = jnp.linalg.svd(m)
        return jnp.linalg.cholesky(m), s, jnp.linalg.solve(m, b)

    _aot.enable(sys.argv[1])
    a = np.random.default_rng(0).normal(size=(5, 5)).astype(np.float32)
    l, s, x = _aot.cached_jit(step)(a, np.ones(5, np.float32))
    np.save(sys.argv[2], np.concatenate([np.ravel(l), s, x]))
    print("traced", len(traced))
""")


def test_fresh_process_runs_a_loaded_linear_algebra_executable(tmp_path):
    script = tmp_path / "step.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    outs = []
    for i in range(2):
        proc = subprocess.run([sys.executable, str(script), str(tmp_path / "exe"), str(tmp_path / f"out{i}.npy")],
                              capture_output=True, text=True, env=env, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]  # a loaded LAPACK call without set-up segfaults
        outs.append(proc.stdout.strip())
    assert outs == ["traced 1", "traced 0"]
    np.testing.assert_array_equal(np.load(tmp_path / "out0.npy"), np.load(tmp_path / "out1.npy"))


def test_builds_never_come_from_jax_persistent_cache(tmp_path, store):
    """Two keys whose functions lower to the same module: the second build must still be compiled (an
    executable from JAX's persistent cache serialises without its machine code)."""
    script = tmp_path / "twice.py"
    script.write_text(textwrap.dedent("""
        import sys
        import jax
        import jax.numpy as jnp
        import numpy as np
        from openpbr_fit import _aot

        jax.config.update("jax_compilation_cache_dir", sys.argv[1] + "/jax")
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        _aot.enable(sys.argv[1] + "/exe")

        traced = []

        def shade(x, label):  # ``label`` changes the key, not the lowered module
            traced.append(label)
            return jnp.sin(x) * jnp.exp(-x) + jnp.cos(x[::-1])

        f = _aot.cached_jit(shade)
        x = np.linspace(0.0, 1.0, 257, dtype=np.float32)
        def plain(y, k):  # not stored by _aot: JAX's cache keeps it
            return jnp.tanh(y * k).sum()

        jax.jit(plain, static_argnums=1)(x, 2.0)  # one compile before the builds and one after them
        print(float(f(x, "a").sum()), float(f(x, "b").sum()))
        jax.jit(plain, static_argnums=1)(x, 3.0)
        print("traced", len(traced))
    """))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    runs = [subprocess.run([sys.executable, str(script), str(tmp_path / "c")], capture_output=True, text=True,
                           env=env, timeout=300) for _ in range(3)]
    for proc in runs:
        assert proc.returncode == 0, proc.stderr[-2000:]
    values = [proc.stdout.splitlines()[0] for proc in runs]
    assert len(set(values)) == 1
    # built once each in the first run; later runs load both (a broken entry would be rebuilt)
    assert [proc.stdout.splitlines()[1] for proc in runs] == ["traced 2", "traced 0", "traced 0"]
    assert len(list((tmp_path / "c" / "exe").glob("*.exe"))) == 2
    # ... and JAX's persistent cache holds nothing of theirs (it could never return them: a name of their own),
    # but still what is compiled outside the store, before and after the builds
    names = [p.name for p in (tmp_path / "c" / "jax").glob("*")]
    assert not [n for n in names if "openpbr_fit_shade" in n]
    assert len([n for n in names if n.startswith("jit_plain")]) == 2, names


def test_least_recently_used_entries_are_evicted(store, monkeypatch):
    f = _aot.CachedJit(_solve)
    b = np.ones(3, dtype=np.float32)
    for s in (1.0, 2.0):
        f(np.eye(3, dtype=np.float32), b, s)
    sizes = {p.name: p.stat().st_size for p in store.glob("*.exe")}
    assert len(sizes) == 2
    old = min(store.glob("*.exe"), key=lambda p: p.stat().st_mtime)
    os.utime(old, (1.0, 1.0))  # the oldest by far
    # three entries exceed the limit, and eviction goes down to 3/4 of it: two entries remain
    monkeypatch.setattr(_aot, "MAX_BYTES", int(1.4 * sum(sizes.values())))
    f(np.eye(3, dtype=np.float32), b, 3.0)
    left = {p.name for p in store.glob("*.exe")}
    assert old.name not in left and len(left) == 2


TRACED = {}


def _traced_flag(x, scale=2.0):
    TRACED["traced"] = True  # runs at trace time only
    return x * scale


def test_cancelled_before_a_call_and_between_build_stages(store):
    x = np.arange(3, dtype=np.float32)
    f = _aot.CachedJit(_traced_flag)
    TRACED.clear()
    with _threads.cancel_when(lambda: True):
        with pytest.raises(_threads.Cancelled):
            f(x)
    assert TRACED == {} and list(store.glob("*.exe")) == []
    # a check that turns true while the function is traced: stopped before the lowering and compile
    with _threads.cancel_when(lambda: TRACED.get("traced", False)):
        with pytest.raises(_threads.Cancelled):
            f(x)
    assert TRACED == {"traced": True}
    assert list(store.glob("*.exe")) == []  # nothing half-built was stored
    np.testing.assert_array_equal(np.asarray(f(x)), 2.0 * x)  # outside the block it builds and runs
    assert len(list(store.glob("*.exe"))) == 1


def test_before_build_gate_runs_before_builds_only(store):
    x = np.ones(2, dtype=np.float32)
    f = _aot.CachedJit(_traced_flag)
    gate = []
    with _threads.cancel_when(lambda: False, before_build=lambda: gate.append(_threads.is_building(0))):
        f(x, 3.0)
        f(x, 3.0)  # a hit in memory: no build, no gate
        _aot.CachedJit(_traced_flag)(x, 3.0)  # loaded from disk: no build either
    assert gate == [False]


def test_prepare_builds_without_running_and_a_call_meanwhile_waits_for_it(store):
    import threading
    import time

    a = np.random.default_rng(2).normal(size=(3, 3)).astype(np.float32)
    b = np.ones(3, dtype=np.float32)
    f = _aot.CachedJit(_solve)
    TRACES.clear()
    started, release = threading.Event(), threading.Event()
    real_build = f._build

    def slow_build(*args):  # holds the build open until the caller's call is waiting on it
        started.set()
        release.wait(30)
        return real_build(*args)

    f._build = slow_build
    with _threads.cancel_when(lambda: False):
        built = _threads.beside(lambda: f.prepare(a, b, 4.0))
    assert started.wait(30)
    out = {}
    caller = threading.Thread(target=lambda: out.setdefault("x", f(a, b, 4.0)["x"]))
    caller.start()
    time.sleep(0.2)
    assert caller.is_alive() and TRACES == []  # the call waits for the prepared build: no second trace
    release.set()
    built.result(30)
    caller.join(30)
    assert TRACES == [4.0] and len(list(store.glob("*.exe"))) == 1
    np.testing.assert_allclose(np.asarray(out["x"]), _expected(a, b, 4.0), rtol=1e-4)
    f.prepare(a, b, 4.0)  # in memory already: nothing is built again
    _aot.CachedJit(_solve).prepare(a, b, 4.0)  # on disk already: a call would load it
    assert TRACES == [4.0]
    with _threads.cancel_when(lambda: True):  # the thread takes the caller's checks: cancelled, quietly
        assert _threads.beside(lambda: f.prepare(a, b, 5.0)).result(30) is None
    assert TRACES == [4.0]


def test_two_calls_of_one_key_build_it_once(store):
    import threading

    a = np.eye(2, dtype=np.float32)
    b = np.ones(2, dtype=np.float32)
    f = _aot.CachedJit(_solve)
    TRACES.clear()
    started, release = threading.Event(), threading.Event()
    real_build = f._build

    def slow_build(*args):
        started.set()
        release.wait(30)
        return real_build(*args)

    f._build = slow_build
    outs = []
    first = threading.Thread(target=lambda: outs.append(f(a, b, 6.0)["x"]))
    first.start()
    assert started.wait(30)
    second = threading.Thread(target=lambda: outs.append(f(a, b, 6.0)["x"]))
    second.start()
    second.join(0.2)
    assert second.is_alive()  # waiting for the first one's build, not building it too
    release.set()
    first.join(30)
    second.join(30)
    assert TRACES == [6.0] and len(outs) == 2
    np.testing.assert_allclose(np.asarray(outs[1]), _expected(a, b, 6.0), rtol=1e-4)


def test_compiler_options_are_part_of_the_key(store, monkeypatch):
    a = np.eye(3, dtype=np.float32)
    b = np.ones(3, dtype=np.float32)
    TRACES.clear()
    _aot.CachedJit(_solve)(a, b, 1.0)
    monkeypatch.setattr(_aot, "COMPILER_OPTIONS", {})  # other options: a build of its own, not the entry above
    out = _aot.CachedJit(_solve)(a, b, 1.0)
    assert len(TRACES) == 2
    assert len(list(store.glob("*.exe"))) == 2
    np.testing.assert_allclose(np.asarray(out["x"]), _expected(a, b, 1.0), rtol=1e-5)


@pytest.mark.parametrize("with_store", [True, False])
def test_an_option_this_jaxlib_does_not_know_is_dropped(tmp_path, monkeypatch, with_store):
    monkeypatch.setattr(_aot, "COMPILER_OPTIONS", {"xla_no_such_option_in_any_jaxlib": True})
    monkeypatch.setattr(_aot, "_OPTIONS_KNOWN", [True])
    folder = _aot.folder()
    if with_store:
        _aot.enable(tmp_path / "exe")
    else:
        _aot.disable()
    try:
        assert _aot.compiler_options() == {"xla_no_such_option_in_any_jaxlib": True}
        a = np.eye(2, dtype=np.float32) * 2.0
        b = np.arange(2, dtype=np.float32)
        out = _aot.CachedJit(_solve)(a, b, 5.0)
        np.testing.assert_allclose(np.asarray(out["x"]), _expected(a, b, 5.0), rtol=1e-5)
        assert _aot.compiler_options() is None
        assert len(list((tmp_path / "exe").glob("*.exe"))) == (1 if with_store else 0)
    finally:
        if folder is None:
            _aot.disable()
        else:
            _aot.enable(folder)


def test_jit_compiles_with_the_options_and_without_an_unknown_one(monkeypatch):
    f = lambda x: jnp.sin(x) * 2.0 + 1.0  # noqa: E731
    x = np.linspace(0.0, 1.0, 5, dtype=np.float32)
    np.testing.assert_allclose(np.asarray(_aot.jit(f)(x)), np.sin(x) * 2.0 + 1.0, rtol=1e-6)
    monkeypatch.setattr(_aot, "COMPILER_OPTIONS", {"xla_no_such_option_in_any_jaxlib": True})
    monkeypatch.setattr(_aot, "_OPTIONS_KNOWN", [True])
    g = _aot.jit(lambda x: jnp.cos(x) - 1.0)
    np.testing.assert_allclose(np.asarray(g(x)), np.cos(x) - 1.0, rtol=1e-6, atol=1e-7)
    assert _aot.compiler_options() is None


TRACE_LOG = []
TRACE_HOLD = {}


def _held_trace(x, tag):
    import threading
    import time
    TRACE_LOG.append((tag, "begin", time.perf_counter(), threading.get_ident()))
    hold = TRACE_HOLD.get(tag)
    if hold is not None:
        assert hold.wait(30)
    TRACE_LOG.append((tag, "end", time.perf_counter(), threading.get_ident()))
    return x * 2.0


def test_builds_trace_one_at_a_time_the_most_urgent_first(store):
    import threading
    import time

    f = _aot.CachedJit(_held_trace)
    x = np.ones(3, dtype=np.float32)
    TRACE_LOG.clear()
    TRACE_HOLD.clear()
    TRACE_HOLD["a"] = threading.Event()
    stop_d = threading.Event()
    outs = {}

    def build(tag, level, check=lambda: False):
        def job():
            try:
                with _threads.cancel_when(check), _threads.urgency(level):
                    outs[tag] = np.asarray(f(x, tag))
            except _threads.Cancelled:
                outs[tag] = "cancelled"
        t = threading.Thread(target=job)
        t.start()
        return t

    a = build("a", 5)
    while not TRACE_LOG:
        time.sleep(0.01)
    # while "a" traces, three more builds wait for their turn: "c" is the most urgent, "d" is cancelled
    b, c, d = build("b", 2), build("c", 1), build("d", 0, stop_d.is_set)
    time.sleep(0.3)
    assert [e[0] for e in TRACE_LOG] == ["a"]
    stop_d.set()
    d.join(30)
    assert outs["d"] == "cancelled"
    TRACE_HOLD["a"].set()
    for t in (a, b, c):
        t.join(30)
    assert [(e[0], e[1]) for e in TRACE_LOG] == [("a", "begin"), ("a", "end"), ("c", "begin"), ("c", "end"),
                                                   ("b", "begin"), ("b", "end")]
    for tag in "abc":
        np.testing.assert_allclose(outs[tag], 2.0 * x)
    # a thread in its turn may take it again (a build inside a build does not wait for itself)
    with _threads._TURNS.turn():
        with _threads._TURNS.turn():
            pass
    assert _threads._TURNS._owner is None and not _threads._TURNS._waiting
    # beside() carries the caller's urgency into its thread
    with _threads.urgency(7):
        assert _threads.beside(lambda: _threads._CANCEL.urgency).result(30) == 7


def test_an_announced_urgency_holds_later_builds_until_its_thread_arrives(store):
    import threading
    import time

    f = _aot.CachedJit(_held_trace)
    x = np.ones(3, dtype=np.float32)
    TRACE_LOG.clear()
    TRACE_HOLD.clear()
    outs = {}

    def build(tag, level, token=None, after=None):
        def job():
            with _threads.urgency(level), (_threads.announced(token) if token else contextlib.nullcontext()):
                outs[tag] = np.asarray(f(x, tag))
                if after is not None:  # the block stays open after the call
                    assert after.wait(30)
        t = threading.Thread(target=job)
        t.start()
        return t

    # two candidates submitted together: the later one asks first, but the earlier one traces first
    early, late = _threads.announce(1), _threads.announce(2)
    b = build("late", 2, late)
    time.sleep(0.3)
    assert TRACE_LOG == []
    a = build("early", 1, early)
    for t in (a, b):
        t.join(30)
    assert [(e[0], e[1]) for e in TRACE_LOG] == [("early", "begin"), ("early", "end"), ("late", "begin"),
                                                   ("late", "end")]
    # an announcement withdrawn before its thread starts (a cancelled future) releases the later builds
    TRACE_LOG.clear()
    dropped = _threads.announce(1)
    c = build("after a dropped one", 2)
    time.sleep(0.3)
    assert TRACE_LOG == []
    dropped.withdraw()
    dropped.withdraw()  # (a second withdrawal does nothing)
    c.join(30)
    assert [e[0] for e in TRACE_LOG] == ["after a dropped one"] * 2
    # a thread that runs an executable it did not have to build arrives, though its block goes on
    TRACE_LOG.clear()
    f(x, "built before")
    TRACE_LOG.clear()
    token, keep_open = _threads.announce(1), threading.Event()
    d = build("built before", 1, token, after=keep_open)
    e = build("after a loaded one", 2)
    e.join(30)
    assert [x_[0] for x_ in TRACE_LOG] == ["after a loaded one"] * 2 and d.is_alive()
    keep_open.set()
    d.join(30)
    assert not _threads._TURNS._announced and not _threads._TURNS._waiting
    for tag in ("early", "late", "after a dropped one", "built before", "after a loaded one"):
        np.testing.assert_allclose(outs[tag], 2.0 * x)


def test_also_cancel_when_keeps_the_present_check(store):
    f = _aot.CachedJit(_held_trace)
    x = np.ones(3, dtype=np.float32)
    outer, inner = [False], [False]
    with _threads.cancel_when(lambda: outer[0]):
        with _threads.also_cancel_when(lambda: inner[0]):
            np.testing.assert_allclose(np.asarray(f(x, "both clear")), 2.0 * x)
            for flags in ((True, False), (False, True)):
                outer[0], inner[0] = flags
                with pytest.raises(_threads.Cancelled):
                    f(x, "either set")
            outer[0] = inner[0] = False
        inner[0] = True  # the inner check ends with its block
        np.testing.assert_allclose(np.asarray(f(x, "outer only")), 2.0 * x)
    with _threads.also_cancel_when(lambda: True):  # without a present check
        with pytest.raises(_threads.Cancelled):
            f(x, "alone")


UNWANTED = [False]


def _cancels_inside(x):
    UNWANTED[0] = True  # the build is no longer wanted once its trace has begun
    _threads.check_cancelled()
    return x + 1.0


def test_a_trace_stops_at_check_cancelled_and_the_next_call_builds_again(store):
    f = _aot.CachedJit(_cancels_inside)
    x = np.ones(2, dtype=np.float32)
    UNWANTED[0] = False
    with _threads.cancel_when(lambda: UNWANTED[0]):
        with pytest.raises(_threads.Cancelled):  # raised inside the trace, through jax, as itself
            f(x)
    assert not store.exists() or not list(store.glob("*.exe"))  # nothing half-built was stored
    assert not _threads._TURNS._waiting and _threads._TURNS._owner is None  # the turn was given back
    np.testing.assert_allclose(np.asarray(f(x)), x + 1.0)  # outside the block the build completes
    assert len(list(store.glob("*.exe"))) == 1
