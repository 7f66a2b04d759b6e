"""requirements/lock.py: the check that `make install` and `make test` run against the lock file."""
from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "requirements" / "lock.py"


def lock_tool(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k != "TORCH_VERSION"} | (env or {})
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=environ, cwd=ROOT)


@pytest.fixture
def exact_lock(tmp_path: Path) -> Path:
    """A lock of exactly what this interpreter has installed (what `make lock` writes)."""
    path = tmp_path / "lock.txt"
    assert lock_tool("--lock", str(path), "write").returncode == 0
    return path


def test_the_shipped_lock_names_the_packages_that_decide_results():
    pins = lock_tool("pins", "torch", "torchrl", "tensordict", "gymnasium", "mujoco", "dm-control", "mypy")
    assert pins.returncode == 0, pins.stderr
    lines = dict(line.split("==") for line in pins.stdout.split())
    assert lines["torchrl"].startswith("0.14.") and lines["tensordict"].startswith("0.14.")
    assert all(v[0].isdigit() for v in lines.values())


def test_an_exact_lock_passes_and_prints_the_versions(exact_lock: Path):
    out = lock_tool("--lock", str(exact_lock), "check")
    assert out.returncode == 0, out.stderr
    assert f"torchrl {importlib.metadata.version('torchrl')}" in out.stdout
    assert f"mujoco {importlib.metadata.version('mujoco')}" in out.stdout


def test_a_version_that_differs_from_the_lock_fails_and_names_the_package(exact_lock: Path):
    real = importlib.metadata.version("tensordict")
    text = exact_lock.read_text().replace(f"tensordict=={real}\n", "tensordict==0.0.1\n")
    exact_lock.write_text(text + "not-a-real-package==1.0\n")
    out = lock_tool("--lock", str(exact_lock), "check")
    assert out.returncode == 1
    assert f"tensordict: locked 0.0.1, installed {real}" in out.stderr
    assert "not-a-real-package: locked 1.0, not installed" in out.stderr


def test_a_package_missing_from_the_lock_fails(exact_lock: Path):
    lines = [line for line in exact_lock.read_text().splitlines() if not line.lower().startswith("numpy==")]
    exact_lock.write_text("\n".join(lines) + "\n")
    out = lock_tool("--lock", str(exact_lock), "check")
    assert out.returncode == 1 and "numpy: installed" in out.stderr and "not in the lock" in out.stderr


def test_torch_follows_a_torch_version_override(exact_lock: Path):
    torch_version = importlib.metadata.version("torch")
    base = torch_version.split("+")[0]
    lines = ["torch==9.9.9" if line.startswith("torch==") else line for line in exact_lock.read_text().splitlines()]
    exact_lock.write_text("\n".join(lines) + "\n")
    # the lock says 9.9.9: without an override that is a difference, with the installed torch as override it is not
    assert "torch: locked 9.9.9" in lock_tool("--lock", str(exact_lock), "check").stderr
    assert lock_tool("--lock", str(exact_lock), "check", env={"TORCH_VERSION": base}).returncode == 0
    out = lock_tool("--lock", str(exact_lock), "check", env={"TORCH_VERSION": "1.0.0"})
    assert out.returncode == 1 and f"torch: TORCH_VERSION=1.0.0, installed {torch_version}" in out.stderr


def test_a_malformed_lock_line_is_named(tmp_path: Path):
    path = tmp_path / "lock.txt"
    path.write_text("# header\ntorch>=2\n")
    out = lock_tool("--lock", str(path), "check")
    assert out.returncode != 0 and "lock line 2 is not 'name==version': 'torch>=2'" in out.stderr
