"""pyproject.toml lists its packages by hand (to install experiments/ as tdc_jax.experiments)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import tdc_jax.experiments

from tdc_jax.train.config import experiments_dirs, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_listed_in_pyproject():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {
        ".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "tdc_jax").rglob("__init__.py")
    }
    assert set(setuptools["packages"]) == on_disk | {"tdc_jax.experiments"}
    assert setuptools["package-dir"] == {"tdc_jax.experiments": "experiments"}


def test_configs_resolve_through_the_installed_package(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no ./experiments here: only the installed tdc_jax.experiments is left
    (installed,) = experiments_dirs()
    assert installed == Path(tdc_jax.experiments.__file__).parent.resolve()
    assert load_config("demo").name == "demo"
