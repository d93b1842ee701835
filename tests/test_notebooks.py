"""The notebooks (jupytext percent-format .py) run as scripts with small settings and write
their figures."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.heavy(2)

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = {
    "face_tour.py": ("mesh_landmarks.png", "tissue.png", "muscles.png", "expressions.png"),
    "inverse.py": ("recovery.png", "identifiability.png", "noise.png", "transducer.png"),
    "neck.py": ("passive_drop.png", "tension_control.png"),
}


def test_every_notebook_is_tested():
    assert sorted(p.name for p in (ROOT / "notebooks").glob("*.py")) == sorted(NOTEBOOKS)
    assert not list((ROOT / "notebooks").glob("*.ipynb")), "commit the .py, not the .ipynb"


# The inverse notebook (synthesis, tracking, fits, a noise sweep, a transducer) takes 3.5-5.5 min
# on 2 cores even small; each of its steps has its own default tests (test_synth, test_track,
# test_fit, test_transducer), so it runs with -m slow to keep the default set under 20 minutes.
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "inverse.py"
                                  else n for n in sorted(NOTEBOOKS)])
def test_notebook_runs_and_writes_its_figures(tmp_path, name):
    env = dict(os.environ, FACEJAX_NOTEBOOK_SMALL="1", FACEJAX_NOTEBOOK_OUT=str(tmp_path),
               MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(ROOT / "notebooks" / name)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    for fig in NOTEBOOKS[name]:
        p = tmp_path / fig
        assert p.is_file() and p.stat().st_size > 10_000, fig
        assert f"figure: {p}" in r.stdout
