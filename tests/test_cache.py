"""Traced programs kept on disk (fitbrdf.cache.Program): a later process loads them instead of
tracing, and gets what jax.jit gives."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import cache, make_model
from fitbrdf.fit.transforms import Layout


@pytest.fixture
def program_dir(tmp_path, monkeypatch):
    folder = tmp_path / "programs"
    folder.mkdir()
    monkeypatch.setattr(cache, "_program_dir", str(folder))
    return folder


def counted(traces):
    def scaled(x, how):
        traces.append(how)
        factor = {"double": 2.0, "triple": 3.0}[how]
        return {"scaled": factor * x, "total": jnp.sum(x)}

    return scaled


def test_a_kept_program_is_loaded_by_a_new_process_without_tracing(program_dir):
    traces = []
    x = jnp.arange(4.0)
    first = cache.Program(counted(traces), "test", static_argnums=(1,))
    out = first(x, "double")
    assert traces == ["double"] and len(list(program_dir.iterdir())) == 1
    # A new Program of the same function and key stands for the next process.
    again = cache.Program(counted(traces), "test", static_argnums=(1,))
    loaded = again(x, "double")
    assert traces == ["double"]
    assert jax.tree.structure(loaded) == jax.tree.structure(out)
    np.testing.assert_array_equal(loaded["scaled"], 2.0 * np.arange(4.0))
    assert float(loaded["total"]) == 6.0
    # Each of a static argument, a shape, a dtype and the key gives another program.
    again(x, "triple")
    again(jnp.arange(5.0), "double")
    again(jnp.arange(4, dtype=jnp.float32), "double")
    cache.Program(counted(traces), "another key", static_argnums=(1,))(x, "double")
    assert len(traces) == 5 and len(list(program_dir.iterdir())) == 5


def test_inside_a_trace_or_on_python_numbers_it_is_jax_jit(program_dir):
    traces = []
    program = cache.Program(counted(traces), "test", static_argnums=(1,))
    inner = jax.jit(lambda x: program(x, "double")["scaled"])(jnp.ones(3))
    np.testing.assert_array_equal(inner, 2.0 * np.ones(3))
    assert float(program(1.5, "triple")["scaled"]) == 4.5
    assert not any(program_dir.iterdir())


def test_a_damaged_program_file_is_traced_again(program_dir):
    traces = []
    cache.Program(counted(traces), "test", static_argnums=(1,))(jnp.ones(2), "double")
    (path,) = program_dir.iterdir()
    path.write_bytes(path.read_bytes()[:100])
    out = cache.Program(counted(traces), "test", static_argnums=(1,))(jnp.ones(2), "double")
    np.testing.assert_array_equal(out["scaled"], [2.0, 2.0])
    assert len(traces) == 2
    cache.Program(counted(traces), "test", static_argnums=(1,))(jnp.ones(2), "double")
    assert len(traces) == 2  # the file written anew is whole


def test_modules_go_in_and_come_out_as_they_are(program_dir):
    model = make_model("ggx+lambert", {"ggx.alpha": 0.2, "lambert.kd": [0.1, 0.2, 0.3]}, n_channels=3)
    layout = Layout.of(model)
    u = layout.to_unconstrained(model)
    for _ in range(2):  # traced and kept, then loaded
        rebuilt = cache.Program(layout.to_model, ("to model", layout))(u)
        assert jax.tree.structure(rebuilt) == jax.tree.structure(model)
        for a, b in zip(jax.tree.leaves(rebuilt), jax.tree.leaves(model)):
            np.testing.assert_allclose(a, b, rtol=1e-12)
    assert len(list(program_dir.iterdir())) == 1


def test_a_lobe_registered_from_outside_fitbrdf_keys_the_programs_by_its_source(program_dir, tmp_path,
                                                                                monkeypatch):
    import importlib

    from fitbrdf.models import LOBES

    source = tmp_path / "outside_lobes.py"
    source.write_text("from fitbrdf.models.lambert import Lambert\n\n\nclass OutsideLambert(Lambert):\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    outside = importlib.import_module("outside_lobes")
    monkeypatch.setitem(LOBES, "outside_lambert", outside.OutsideLambert)
    traces = []

    def call():
        return cache.Program(counted(traces), "test", static_argnums=(1,))(jnp.ones(2), "double")

    call()
    call()
    assert len(traces) == 1
    source.write_text(source.read_text() + "# edited: its programs may trace differently\n")
    call()
    assert len(traces) == 2 and len(list(program_dir.iterdir())) == 2
    # A lobe without a source file (defined in a notebook) names no version: nothing is kept.
    monkeypatch.setattr(outside.OutsideLambert, "__module__", "defined_in_a_notebook")
    call()
    assert len(traces) == 3 and len(list(program_dir.iterdir())) == 2


@pytest.mark.parametrize("kept", [True, False], ids=["kept", "jit"])
def test_compile_ahead_compiles_without_running_and_the_call_compiles_nothing(kept, tmp_path, monkeypatch):
    folder = tmp_path / "programs"
    folder.mkdir()
    monkeypatch.setattr(cache, "_program_dir", str(folder) if kept else None)
    traces = []
    # A shape no other test compiles, so that JAX's in-memory caches hold nothing for it.
    x = jax.block_until_ready(jnp.arange(7.0) + (10.0 if kept else 20.0))
    compiles = []

    def on_event(event, seconds, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        program = cache.Program(counted(traces), f"ahead {kept}", static_argnums=(1,))
        program.compile_ahead(x, "triple")
        assert len(compiles) == 1 and traces == ["triple"]
        program.compile_ahead(x, "triple")
        out = program(x, "triple")
        assert len(compiles) == 1
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
    np.testing.assert_array_equal(out["scaled"], 3.0 * np.asarray(x))
    assert len(list(folder.iterdir())) == (1 if kept else 0)
