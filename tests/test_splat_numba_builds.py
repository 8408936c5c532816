"""The numba splatter's two compositing builds: the vector-IR build and the plain-numba
build give the same maps bit for bit, and a failing IR build falls back to the plain one with one warning."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

pytest.importorskip("numba", reason="needs numba (the fast extra)")
from gaussianbev.runtime.errors import GbevWarning  # noqa: E402
from gaussianbev.runtime.geometry.bev_grid import BevGrid  # noqa: E402
from gaussianbev.runtime.splat import numba_backend as nb  # noqa: E402
from gaussianbev.runtime.splat.workload import canonical_workload  # noqa: E402

ODD = BevGrid(-20.0, 21.0, -19.0, 20.0, 0.5)  # 82 x 78: partial tiles on both axes
CASES = [dict(seed=0), dict(seed=1), dict(seed=3, m=3000, c=20), dict(seed=4, m=2000, c=33, grid=ODD)]


def _maps(kernel, wl):
    _, args, c = nb._stages(*wl.arrays(), wl.grid)
    out = np.full((c,) + wl.grid.shape, np.nan, np.float32)  # every cell must be written
    pairs = kernel(*args, out)
    return pairs, out


def _ir_builds() -> bool:
    try:
        if nb._IR_ERROR is not None:
            return False
        nb._ir_check()
        return True
    except Exception:  # noqa: BLE001
        return False


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items() if k != "grid"))
def test_plain_build_equals_ir_build_bit_for_bit(case):
    if not _ir_builds():
        pytest.skip("the IR build does not work with this numba: only the plain build runs here")
    wl = canonical_workload(**case)
    pairs_ir, map_ir = _maps(nb.composite_ir, wl)
    pairs, map_plain = _maps(nb.composite, wl)
    assert np.array_equal(pairs, pairs_ir)
    assert map_plain.tobytes() == map_ir.tobytes()


def test_plain_build_matches_numpy():
    """The plain build alone (as where the IR build fails) against the NumPy splatter."""
    from gaussianbev.runtime.splat.numpy_backend import splat_bev

    wl = canonical_workload(seed=3, m=3000, c=20)
    ref, ref_stats = splat_bev(*wl.arrays(), wl.grid)
    pairs, bev = _maps(nb.composite, wl)
    assert np.abs(bev - ref).max() < 1e-4
    assert int(pairs.sum()) == ref_stats.pairs_composited


@pytest.fixture
def fresh_choice(monkeypatch):
    """Forget this process's choice of build (monkeypatch puts it back after the test)."""
    monkeypatch.setattr(nb, "_composite_kernel", None)
    monkeypatch.setattr(nb, "build", None)
    monkeypatch.delenv(nb.PLAIN_ENV, raising=False)
    return monkeypatch


def _splat_twice(wl):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        first, stats = nb.splat_bev_numba(*wl.arrays(), wl.grid)
        second, _ = nb.splat_bev_numba(*wl.arrays(), wl.grid)
    assert np.array_equal(first, second)
    return first, stats, [w for w in seen if issubclass(w.category, GbevWarning)]


@pytest.mark.parametrize("failure", ["import", "compile", "differs"])
def test_failing_ir_build_falls_back_to_plain_with_one_warning(fresh_choice, failure):
    wl = canonical_workload(seed=2)
    _, ref = _maps(nb.composite, wl)
    if failure == "import":  # e.g. an llvmlite without typed pointers
        fresh_choice.setattr(nb, "_IR_ERROR", AttributeError("'IntType' object has no attribute 'as_pointer'"))
    elif failure == "compile":
        def broken(*args):
            raise RuntimeError("LLVM IR parsing error\n<string>:12: error: expected type")
        fresh_choice.setattr(nb, "composite_ir", broken)
    else:
        def wrong(*args):
            args[-1][:] = 0.0
            return np.zeros(args[5].shape[0], np.int64)
        fresh_choice.setattr(nb, "composite_ir", wrong)
    bev, stats, warned = _splat_twice(wl)
    assert nb.build == "plain" and nb._composite_kernel is nb.composite
    assert len(warned) == 1  # chosen once per process, said once
    message = str(warned[0].message)
    assert "plain-numba build" in message and f"numba {nb.numba.__version__}" in message
    assert "\n" not in message
    assert bev.tobytes() == ref.tobytes()
    assert stats.pairs_composited > 0


def test_working_ir_build_is_chosen_without_a_warning(fresh_choice):
    if not _ir_builds():
        pytest.skip("the IR build does not work with this numba")
    _, _, warned = _splat_twice(canonical_workload(seed=0, m=200, c=16))
    assert nb.build == "ir" and not warned


def test_env_forces_the_plain_build_in_a_fresh_process(tmp_path):
    wl_args = "seed=1, m=2000, c=33"
    code = ("import numpy as np\n"
            "from gaussianbev.runtime.splat import get_splatter, numba_backend as nb\n"
            "from gaussianbev.runtime.splat.workload import canonical_workload\n"
            f"wl = canonical_workload({wl_args})\n"
            "bev, _ = get_splatter('numba')(*wl.arrays(), wl.grid)\n"
            f"np.save({str(tmp_path / 'bev.npy')!r}, bev)\n"
            "print(nb.build)")
    env = dict(os.environ, **{nb.PLAIN_ENV: "1"})
    out = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code], capture_output=True,
                         text=True, env=env, check=True)
    assert out.stdout.strip() == "plain"
    wl = canonical_workload(seed=1, m=2000, c=33)
    ref, _ = nb.splat_bev_numba(*wl.arrays(), wl.grid)  # this process's build (IR where it works)
    assert np.load(tmp_path / "bev.npy").tobytes() == ref.tobytes()
