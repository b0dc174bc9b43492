"""docs/tutorial.ipynb runs top to bottom (nbclient, a fresh kernel, from docs/) within three
minutes and shows its figures."""
import os
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

DOCS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "docs")


def test_tutorial_runs_with_its_figures_in_three_minutes():
    nb = nbformat.read(os.path.join(DOCS, "tutorial.ipynb"), as_version=4)
    client = nbclient.NotebookClient(nb, timeout=180, kernel_name="python3",
                                     resources={"metadata": {"path": DOCS}})
    t0 = time.perf_counter()
    client.execute()
    wall = time.perf_counter() - t0
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {}) or "image/gif" in o.get("data", {})]
    assert len(images) >= 4                           # funnels, Drake's swing-up, the walker twice
    assert wall <= 180, f"the tutorial took {wall:.0f} s"
