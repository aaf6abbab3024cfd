"""The layout holds: every module imports, and the ground floor loads neither the QP solver nor the UI.

The layering itself (hub on top, roles independent, revisor at the bottom) is checked by ``lint-imports``
in ``make test``; these tests catch what a static import graph cannot: a name imported from a module that
no longer defines it (an ImportError only at run time), and what a module loads transitively.
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pytest

PACKAGES = ("revisor", "perception_bridge", "revision_worker", "vehicle_agents", "dashboard", "hub")


def _modules() -> list[str]:
    out = []
    for name in PACKAGES:
        pkg = importlib.import_module(name)
        out.append(name)
        out += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{name}.")]
    return out


@pytest.mark.parametrize("module", _modules())
def test_every_module_imports(module):
    importlib.import_module(module)


@pytest.mark.parametrize(("module", "must_not_load"), [
    ("revisor.maps", ("piqp", "viser", "zenoh", "revision_worker", "hub")),
    ("revisor.messages", ("piqp", "viser", "zenoh")),
    ("dashboard.model", ("piqp", "zenoh", "revision_worker")),
    ("dashboard.barrier_outline", ("piqp", "revision_worker")),
    ("perception_bridge.camera", ("piqp", "zenoh", "revision_worker")),
    ("vehicle_agents.agent", ("piqp", "zenoh", "revision_worker")),
    ("revision_worker.cycle", ("zenoh", "viser", "hub")),
])
def test_a_module_loads_only_its_layer(module, must_not_load):
    code = (f"import sys, {module}; "
            f"print(','.join(m for m in {must_not_load!r} if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                            timeout=60).stdout.strip()
    assert loaded == "", f"importing {module} loaded {loaded}"
