"""The import direction of docs/design.md ("Import direction"), read from the source with ast: every
`import` and `from ... import` of a tdc_jax module, at module level or inside a function, goes down the
layers, never up and never sideways to another group of the same layer; and the finer claims of that
section hold. A new module must be placed in LAYERS, which is the diagram of the design page."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tdc_jax"

# Top to bottom; each layer is a list of groups; a group is module-name prefixes. Within a group modules
# import each other freely.
LAYERS: list[list[tuple[str, ...]]] = [
    [("tdc_jax.__main__", "tdc_jax.cli")],
    [("tdc_jax.pretrained",)],
    [
        ("tdc_jax.predict", "tdc_jax.camera", "tdc_jax.pose", "tdc_jax.pointcloud"),
        ("tdc_jax.train", "tdc_jax.configs"),
    ],
    [("tdc_jax.inference",)],
    [("tdc_jax.model",), ("tdc_jax.losses",)],
    [("tdc_jax.data",)],
    [
        (
            "tdc_jax",  # the package's __init__: the XLA flags, first
            "tdc_jax._xla_flags",
            "tdc_jax.geometry",
            "tdc_jax.kernels",
            "tdc_jax.cache",
            "tdc_jax.metrics",
            "tdc_jax.baselines",
            "tdc_jax.composite",
            "tdc_jax.files",
            "tdc_jax.visualize",
        )
    ],
]


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


MODULES = _modules()
assert len(MODULES) > 40, PACKAGE


def imports_of(name: str) -> set[str]:
    """The tdc_jax modules `name` imports anywhere in its source."""
    out = set()
    for node in ast.walk(ast.parse(MODULES[name].read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert not node.level, f"{name}: a relative import (the package imports by absolute name)"
            base = node.module
            # `from tdc_jax.train import inputs` imports the module tdc_jax.train.inputs.
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        out.update(t for t in targets if t == "tdc_jax" or t.startswith("tdc_jax."))
    return out - {name}


def place(name: str) -> tuple[int, int]:
    """(layer, group) of a module: its longest matching prefix in LAYERS."""
    best = None
    for layer, groups in enumerate(LAYERS):
        for group, prefixes in enumerate(groups):
            for prefix in prefixes:
                if name == prefix or name.startswith(prefix + "."):
                    if best is None or len(prefix) > best[0]:
                        best = (len(prefix), layer, group)
    assert best is not None, f"{name} is in no layer: place it in LAYERS and in docs/design.md"
    return best[1], best[2]


def test_imports_run_down_the_layers_without_exception():
    wrong = []
    for name in sorted(MODULES):
        here = place(name)
        for target in sorted(imports_of(name)):
            there = place(target)
            if there[0] < here[0] or (there[0] == here[0] and there[1] != here[1]):
                wrong.append(f"{name} -> {target}")
    assert not wrong, "imports against the direction of docs/design.md:\n" + "\n".join(wrong)


@pytest.mark.parametrize(
    ("module", "allowed"),
    [
        ("tdc_jax.geometry", {"tdc_jax.kernels"}),  # usable on its own
        ("tdc_jax.kernels", {"tdc_jax.cache"}),
        ("tdc_jax.metrics", set()),
        ("tdc_jax.baselines", set()),
        # the forward, and its programs in the user cache (written atomically): below training
        ("tdc_jax.inference", {"tdc_jax.model", "tdc_jax.cache", "tdc_jax.files"}),
    ],
)
def test_the_bottom_modules_import_only_what_the_design_says(module, allowed):
    assert imports_of(module) <= allowed


def test_the_model_reads_no_files_and_prediction_never_imports_training():
    model = {t for m in MODULES if m.startswith("tdc_jax.model") for t in imports_of(m)}
    assert {t for t in model if not t.startswith("tdc_jax.model")} <= {
        "tdc_jax.geometry",
        "tdc_jax.kernels",
        "tdc_jax.data.schema",  # the batch contract: key names only
    }
    for m in ("tdc_jax.predict", "tdc_jax.camera", "tdc_jax.pose", "tdc_jax.pointcloud", "tdc_jax.composite"):
        assert not {t for t in imports_of(m) if t.startswith("tdc_jax.train")}, m


def test_the_check_sees_function_level_imports():
    # The check cannot pass by missing imports: it finds those inside a function body too.
    assert "tdc_jax.train.checkpoint" in imports_of("tdc_jax.train.evaluate")  # inside evaluate_run
    assert "tdc_jax.inference" in imports_of("tdc_jax.train.evaluate")
    assert "tdc_jax.train.evaluate" in imports_of("tdc_jax.train.loop")  # inside _validate
    assert imports_of("tdc_jax.model") >= {"tdc_jax.model.network"}  # `from tdc_jax.model.network import`
