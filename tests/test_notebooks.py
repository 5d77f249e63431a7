"""The notebooks run top to bottom on tiny data (nbclient, the kernel of this interpreter).

Their outputs are cleared in the repository; this executes them in memory and fails on the
first cell that raises. All three together stay within CI's 3-minute share.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _jax_cache import cache_dir, compilation_cache  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _compile_once(tmp_path_factory):
    # The kernels read JAX_COMPILATION_CACHE_DIR: programs the experiment tests compiled
    # (the smoke network, its train steps) are not compiled again in the notebooks.
    with compilation_cache(cache_dir(tmp_path_factory)):
        yield


NAMES = ["01_quickstart.ipynb", "02_f2f_and_gradients.ipynb", "03_evaluate_trajectories.ipynb", "04_real_kitti.ipynb"]
NEEDS_SHARED_DATA = {"04_real_kitti.ipynb"}  # real KITTI frames: skipped where ../shared is absent
# 04 matches a real pair with DISK + LightGlue and 60 with SIFT: 418 s on the loaded 2-core machine
RUNS = [pytest.param(n, marks=pytest.mark.slow) if n in NEEDS_SHARED_DATA else n for n in NAMES]


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stored_without_outputs(name):
    nb = json.loads((NOTEBOOKS / name).read_text())
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell.get("outputs", []) == [] and cell.get("execution_count") is None, f"{name}: clear the outputs"


@pytest.mark.parametrize("name", RUNS)
def test_notebook_runs(name, monkeypatch, tmp_path, request):
    if name in NEEDS_SHARED_DATA:
        monkeypatch.setenv("RAUMVO_SHARED_DATA", str(request.getfixturevalue("shared_data")))
        monkeypatch.setenv("RAUMVO_REAL_KITTI_WORK", str(tmp_path / "no_cached_results"))  # its small-work path
    nbformat = pytest.importorskip("nbformat", reason="notebook tests need the test extra (pip install -e '.[test]')")
    nbclient = pytest.importorskip("nbclient", reason="notebook tests need the test extra (pip install -e '.[test]')")
    pytest.importorskip("ipykernel", reason="notebook tests need the test extra (pip install -e '.[test]')")
    repo = str(NOTEBOOKS.parent)
    # The kernel is a new process: it must import this checkout's raumvo_jax and draw off-screen.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([repo] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("RAUMVO_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    if name == "01_quickstart.ipynb":
        # The quickstart trains the smoke network the experiment tests trained already; in the
        # tests' float64-enabled mode its programs are the same ones, read from the cache.
        monkeypatch.setenv("JAX_ENABLE_X64", "1")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
