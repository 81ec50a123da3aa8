"""What a non-editable install ships: every package under tdc_jax/, the configs, the kernel source."""

from __future__ import annotations

import tomllib
from pathlib import Path

from setuptools import find_packages

from tdc_jax.train.config import config_names, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_under_tdc_jax_is_found_and_nothing_else():
    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    found = set(find_packages(ROOT, include=find["include"]))
    on_disk = {".".join(i.parent.relative_to(ROOT).parts) for i in (ROOT / "tdc_jax").rglob("__init__.py")}
    assert found == on_disk and "tdc_jax.configs" in found


def test_config_names_come_from_the_package_not_the_current_directory(tmp_path, monkeypatch):
    # A stray ./experiments/demo.py (or ./demo.py) in the working directory is never executed.
    (tmp_path / "experiments").mkdir()
    trap = "raise SystemExit('executed a config from the current directory')\n"
    (tmp_path / "experiments" / "demo.py").write_text(trap)
    monkeypatch.chdir(tmp_path)
    assert load_config("demo").name == "demo"
    assert {"clearpose", "demo", "smoke", "transcg"} <= set(config_names())
    assert "common" not in config_names()


def test_every_renderer_asset_is_shipped_and_licensed():
    from tdc_jax.data.synth import assets

    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    patterns = globs["tdc_jax.data.synth.assets"]
    files = [p for p in assets.ROOT.rglob("*") if p.is_file() and p.suffix in (".jpg", ".exr", ".md")]
    shipped = {p for p in files if any(p.relative_to(assets.ROOT).match(g) for g in patterns)}
    assert shipped == set(files) and len(files) == len(assets.PHOTOS) + len(assets.HDRIS) + 1
    licences = (assets.ROOT / "LICENSES.md").read_text()
    for name in assets.PHOTOS + assets.HDRIS:
        assert f"`{name}`" in licences or f"{name}.jpg" in licences, name
        assert any((assets.ROOT / ("photos" if name in assets.PHOTOS else "hdri")).glob(f"{name}.*")), name
    for name in assets.PHOTOS:
        img = assets.photo(name)
        assert img.ndim == 3 and img.shape[2] == 3 and 0.0 <= img.min() and img.max() <= 1.0
