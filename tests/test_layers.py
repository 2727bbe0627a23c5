"""The package's layers (docs/design.md, "Layers"): every import runs down them, and no stage
or the SLAM core can reach the ground truth."""

import ast
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "bathyslam"

# lowest first; a module belongs to the layer of the longest prefix naming it
LAYERS = [
    ("foundation", ["bathyslam", "bathyslam.errors", "bathyslam.extras", "bathyslam.clock",
                    "bathyslam.geometry", "bathyslam.outputs", "bathyslam.config",
                    "bathyslam.compute"]),
    ("survey data", ["bathyslam.survey", "bathyslam.truth", "bathyslam.crs", "bathyslam.io",
                     "bathyslam.trajectory_io"]),
    ("sources", ["bathyslam.sim", "bathyslam.dataset"]),
    ("stages", ["bathyslam.navigation", "bathyslam.submaps", "bathyslam.scales", "bathyslam.pcss",
                "bathyslam.candidates", "bathyslam.registration", "bathyslam.loops",
                "bathyslam.absolute", "bathyslam.batch", "bathyslam.calibration",
                "bathyslam.heading", "bathyslam.graph", "bathyslam.uncertainty",
                "bathyslam.mapping", "bathyslam.products", "bathyslam.track",
                "bathyslam.run_folder", "bathyslam.odometry"]),
    ("core", ["bathyslam.window", "bathyslam.journal", "bathyslam.core", "bathyslam.stats",
              "bathyslam.stage_log"]),
    ("evaluation", ["bathyslam.evaluation", "bathyslam.loop_table", "bathyslam.report",
                    "bathyslam.summary", "bathyslam.viz"]),
    ("run", ["bathyslam.pipeline"]),
    ("applications", ["bathyslam.benchmark", "bathyslam.cli", "bathyslam.__main__"]),
]
BLIND = ("stages", "core")  # the layers that must not see truth


def _name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = sorted(_name(p) for p in ROOT.rglob("*.py"))


def layer_of(module: str) -> int:
    best = max(((len(prefix), n) for n, (_, prefixes) in enumerate(LAYERS) for prefix in prefixes
                if module == prefix or module.startswith(prefix + ".")), default=None)
    assert best is not None, f"{module} is in no layer: add it to LAYERS (and docs/design.md)"
    return best[1]


def imports(module: str) -> set[str]:
    """Every bathyslam module `module` imports anywhere in its code (in functions and
    TYPE_CHECKING blocks too)."""
    path = ROOT.parent / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = ROOT.parent / module.replace(".", "/") / "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bathyslam"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names
                    if f"{node.module}.{a.name}" in MODULES}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("bathyslam")}
    return out - {module}


def test_every_import_runs_down_the_layers():
    up = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})"
          for m in MODULES for d in sorted(imports(m)) if layer_of(d) > layer_of(m)]
    assert not up, "\n".join(up)


def test_the_layer_walk_sees_an_upward_import():
    """The walk above is not vacuous: a module of the core imports the pipeline's."""
    assert layer_of("bathyslam.pipeline") > layer_of("bathyslam.core")
    assert "bathyslam.window" in imports("bathyslam.core")
    assert "bathyslam.truth" in imports("bathyslam.dataset")


@pytest.mark.parametrize("layer", BLIND)
def test_no_stage_and_not_the_core_can_reach_the_truth(layer):
    """Truth travels apart from the survey: no stage module imports it, and importing one
    (in a fresh interpreter) does not load it."""
    modules = [m for m in MODULES if LAYERS[layer_of(m)][0] == layer]
    assert modules
    assert not [m for m in modules if "bathyslam.truth" in imports(m)]
    code = ("import importlib, sys\n"
            f"for m in {modules!r}:\n"
            "    importlib.import_module(m)\n"
            "    assert 'bathyslam.truth' not in sys.modules, m\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT.parent)


def test_a_survey_holds_no_truth():
    from bathyslam.survey import Survey

    assert not [f.name for f in fields(Survey) if "true" in f.name or "truth" in f.name]
