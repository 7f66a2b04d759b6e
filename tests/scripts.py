"""The command-line scripts of ``recipes/`` and ``bench/`` as modules, for the tests of their functions."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relative: str, name: str | None = None):
    """The script ``ROOT/<relative>`` loaded as a module (scripts are not part of a package)."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(name or f"crail_script_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def recipe_script(name: str):
    """``recipes/<name>.py`` as a module."""
    return load_script(f"recipes/{name}.py", f"crail_recipe_{name}")
