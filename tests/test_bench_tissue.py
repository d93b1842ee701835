"""Smoke test of experiments/bench/bench_tissue.py: a --quick run on level 0 writes its JSON."""

import json
import os
import subprocess
import sys

import pytest

SCRIPT = os.path.join(os.path.dirname(__file__), "..", "experiments", "bench", "bench_tissue.py")

KEYS = [
    "level", "surface_vertices", "free_nodes", "springs", "elements", "stable_dt_s",
    "processor", "cpu_count", "jax", "backend",
    "steps_per_s", "spring_updates_per_s", "realtime_factor_explicit",
    "numpy_steps_per_s", "ratio_vs_numpy", "numpy_check_force_rel", "numpy_check_x_max_abs_m",
    "realtime_factor_implicit", "implicit_error_max_m", "implicit_error_rel",
    "implicit_error_horizon_s",
    "grad_200_s", "grad_200_ckpt_s", "grad_1000_s", "grad_1000_ckpt_s",
    "grad_200_mb", "grad_200_ckpt_mb", "grad_1000_mb", "grad_1000_ckpt_mb", "memory_method",
    "equilibrium_s", "equilibrium_compile_s", "equilibrium_sag_max_m", "targets",
]


@pytest.mark.slow  # a benchmark run (1000-step gradients, the numpy baseline): ~80 s on 2 cores
def test_bench_tissue_quick(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, SCRIPT, "--quick", "--level", "0", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    missing = [k for k in KEYS if k not in res]
    assert not missing, missing
    assert res["level"] == 0 and res["quick"] is True
    assert res["springs"] > 0 and res["free_nodes"] == 3 * res["surface_vertices"]
    for k in ("steps_per_s", "numpy_steps_per_s", "realtime_factor_implicit", "grad_1000_ckpt_s",
              "grad_1000_ckpt_mb", "equilibrium_s", "implicit_error_max_m"):
        assert res[k] > 0, k
    assert res["numpy_check_force_rel"] < 1e-4
    assert set(res["targets"]) == {"ratio_vs_numpy", "realtime_factor_implicit"}
