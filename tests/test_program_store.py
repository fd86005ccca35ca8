"""Traced programs kept on disk (``jaxfuse._program_store``): the same answers as
``eqx.filter_jit``, no tracing in a second process, and nothing stored that another
process could misread."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfuse import _program_store as store
from jaxfuse.calib import EdgeData, Term, edge_residuals
from jaxfuse.calib._refine import _free_mask, _solve, default_solver
from jaxfuse.geometry import PinholeCamera

_REPO = Path(__file__).resolve().parent.parent


class Scaled(eqx.Module):
    gain: jax.Array
    offset: float
    shape: callable = eqx.field(static=True)


class _Power:
    def __init__(self, p):
        self.p = p

    def apply(self, x):
        return x ** self.p


def _scaled(x, module: Scaled, power: int):
    return (module.shape(x) ** power * module.gain + module.offset, jnp.sum(x))


program = store.stored_jit(_scaled)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(store, "_programs", {})
    store.use_store(tmp_path / "traced")
    yield tmp_path / "traced"
    store.use_store(None)


def _args(offset=0.5, shape=jnp.sin, x=None):
    x = jnp.linspace(0.0, 2.0, 7, dtype=jnp.float32) if x is None else x
    return x, Scaled(jnp.float32(3.0), offset, shape), 2


def test_stored_program_answers_as_filter_jit_and_is_read_back(folder, monkeypatch):
    want = eqx.filter_jit(_scaled)(*_args())
    got = program(*_args())
    assert isinstance(got, tuple) and len(got) == 2
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    files = list(folder.iterdir())
    assert len(files) == 1 and files[0].name.startswith("_scaled-")
    monkeypatch.setattr(store, "_programs", {})  # as a new process finds it
    for a, b in zip(program(*_args()), want):
        np.testing.assert_array_equal(a, b)
    assert list(folder.iterdir()) == files


def _norm(x):
    return jnp.sqrt(jnp.sum(x * x))


def test_a_function_of_one_array_out_gets_one_array_back(folder, monkeypatch):
    norm = store.stored_jit(_norm)
    assert norm(jnp.ones(4)).shape == ()
    monkeypatch.setattr(store, "_programs", {})
    np.testing.assert_allclose(norm(jnp.ones(4)), 2.0)
    assert next(folder.iterdir()).read_bytes().startswith(b"array\n")


def test_static_values_and_shapes_get_their_own_programs(folder):
    program(*_args())
    program(*_args(offset=0.25))       # a static float
    program(*_args(shape=jnp.cos))     # a static function
    program(*_args(x=jnp.zeros(5)))    # another shape
    np.testing.assert_allclose(program(*_args(offset=0.25))[0],
                               _scaled(*_args(offset=0.25))[0], rtol=1e-6)
    np.testing.assert_allclose(program(*_args(shape=jnp.cos))[0],
                               _scaled(*_args(shape=jnp.cos))[0], rtol=1e-6)
    assert len(list(folder.iterdir())) == 4


def test_committed_and_uncommitted_arrays_share_one_compiled_program(folder):
    x = np.linspace(0.0, 2.0, 7).astype(np.float32)
    program(x, Scaled(np.float32(3.0), 0.5, jnp.sin), 2)
    program(jax.device_put(jnp.asarray(x), jax.devices()[0]),
            Scaled(jnp.float32(3.0), 0.5, jnp.sin), 2)
    ((compiled, _),) = store._programs.values()
    assert compiled._cache_size() == 1


def test_calls_it_cannot_key_run_unstored(folder):
    for shape in (lambda x: x + 1.0, _Power(3.0).apply):  # mean nothing in another process
        np.testing.assert_allclose(program(*_args(shape=shape))[0],
                                   _scaled(*_args(shape=shape))[0], rtol=1e-6)
    batched = jax.vmap(lambda x: program(x, Scaled(jnp.float32(3.0), 0.5, jnp.sin), 2)[0])(
        jnp.ones((3, 7)))                           # traced arguments
    np.testing.assert_allclose(batched, np.broadcast_to(_scaled(*_args(x=jnp.ones(7)))[0],
                                                        (3, 7)), rtol=1e-6)
    assert not folder.exists() or not any(folder.iterdir())


def test_a_corrupt_file_is_replaced_and_an_unwritable_folder_passed_over(folder, tmp_path,
                                                                       monkeypatch):
    program(*_args())
    (path,) = folder.iterdir()
    path.write_bytes(path.read_bytes()[:100])
    monkeypatch.setattr(store, "_programs", {})
    np.testing.assert_allclose(program(*_args())[0], _scaled(*_args())[0], rtol=1e-6)
    assert path.stat().st_size > 100
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    store.use_store(blocker / "traced")
    monkeypatch.setattr(store, "_programs", {})
    np.testing.assert_allclose(program(*_args())[0], _scaled(*_args())[0], rtol=1e-6)


def test_a_second_process_calls_the_stored_program_without_tracing(tmp_path):
    script = tmp_path / "twice.py"
    script.write_text(textwrap.dedent("""
        import sys
        import jax.numpy as jnp
        from jaxfuse import _program_store as store

        def body(x, scale):
            print("traced", flush=True)
            return (jnp.sin(x) * scale,)

        store.use_store(sys.argv[1])
        print(store.stored_jit(body)(jnp.arange(3.0), 2.0)[0].tolist())
    """))

    def run():
        return subprocess.run([sys.executable, str(script), str(tmp_path / "traced")],
                              cwd=_REPO, capture_output=True, text=True, timeout=120,
                              check=True).stdout.split("\n")

    first, second = run(), run()
    assert first[0] == "traced" and second[0] != "traced"
    assert first[1] == second[0]
    np.testing.assert_allclose(eval(second[0]), np.sin(np.arange(3.0)) * 2, rtol=1e-6)


def test_a_refinements_arguments_can_be_keyed():
    """The calibration's solver, terms and camera describe themselves stably: a lambda
    or a closure among them would turn the store off for every ``jaxfuse calibrate``."""
    data = EdgeData(jnp.zeros((4, 3)), jnp.ones(4, bool), jnp.zeros((375, 1242)))
    camera = PinholeCamera(fx=700.0, fy=700.0, cx=600.0, cy=180.0, width=1242, height=375)
    args = (jnp.eye(4), (Term(edge_residuals, data),), camera, default_solver(),
            _free_mask(None), 50, 30, jnp.float32(0.0))
    assert store._key(_solve.__wrapped__, args) is not None


def test_the_cli_keeps_programs_beside_the_compile_cache(tmp_path):
    code = ("from jaxfuse.cli import use_compile_cache; from jaxfuse import _program_store as s; "
            "print(use_compile_cache(), s._folder)")
    env = {"PATH": "/usr/bin:/bin", "JAXFUSE_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], cwd=_REPO, env=env, capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    assert out == [str(tmp_path), str(tmp_path / "traced")]
