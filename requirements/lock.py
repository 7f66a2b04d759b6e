"""The lock file: the exact versions the test suite passed with.

    python requirements/lock.py check          # every installed version equals the lock's (exit 1 if not)
    python requirements/lock.py write          # rewrite the lock from what is installed (make lock)
    python requirements/lock.py pins NAME ...  # NAME==VERSION from the lock, one per line (bench/device_wheels.sh)

``--lock PATH`` (first) reads or writes another lock file.

torch is the one exception: it is installed from the Makefile's ``TORCH_VERSION``, and when that
variable differs from the lock's torch, ``check`` compares torch against it instead.
"""
from __future__ import annotations

import importlib.metadata
import os
import re
import subprocess
import sys
from pathlib import Path

LOCK = Path(__file__).with_name("lock.txt")
HEADER = """\
# The exact versions the test suite passed with (Python {python}, Linux x86_64, CPU torch).
# make install, make test and .ci/run install with these as pip constraints; torch comes from
# the Makefile's TORCH_VERSION. Refresh after a deliberate upgrade: make lock (docs/install.md).
"""
# printed by `check`, the versions that decide results
SHOWN = ("torch", "torchrl", "tensordict", "gymnasium", "mujoco", "dm-control", "numpy", "hydra-core", "ray", "mypy", "ruff")


def normalize(name: str) -> str:
    """PEP 503: ``dm_control`` and ``DM-Control`` are one package."""
    return re.sub(r"[-_.]+", "-", name).lower()


def base_version(version: str) -> str:
    """``2.13.0+cpu`` -> ``2.13.0`` (the local label names the build, not the release)."""
    return version.split("+", 1)[0]


def read_lock(text: str) -> dict[str, str]:
    """name -> version of every ``name==version`` line (comments and blank lines skipped)."""
    pins = {}
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if "==" not in line:
            raise ValueError(f"lock line {number} is not 'name==version': {line!r}")
        name, version = line.split("==", 1)
        pins[normalize(name)] = version.strip()
    return pins


def installed() -> dict[str, str]:
    """name -> version of every distribution importable here (the project itself left out)."""
    out = {}
    for dist in importlib.metadata.distributions():
        name = dist.metadata["Name"]
        if name and normalize(name) != "crail-torchrl":
            out[normalize(name)] = dist.version
    return out


def differences(lock: dict[str, str], have: dict[str, str], torch_version: str | None = None) -> list[str]:
    """What differs between the lock and the installed versions, one line each (empty: they agree).

    ``torch_version`` (the Makefile's ``TORCH_VERSION``): when it is not the lock's torch, torch is
    compared against it instead, on the release number alone.
    """
    lines = []
    for name in sorted(set(lock) | set(have)):
        want, got = lock.get(name), have.get(name)
        if name == "torch" and torch_version and got is not None and base_version(torch_version) != base_version(want or ""):
            if base_version(got) != base_version(torch_version):
                lines.append(f"torch: TORCH_VERSION={torch_version}, installed {got}")
            continue
        if want is None:
            lines.append(f"{name}: installed {got}, not in the lock")
        elif got is None:
            lines.append(f"{name}: locked {want}, not installed")
        elif got != want:
            lines.append(f"{name}: locked {want}, installed {got}")
    return lines


def freeze() -> str:
    """``pip freeze --all`` of this environment without the project itself, under the lock's header."""
    text = subprocess.run([sys.executable, "-m", "pip", "freeze", "--all", "--exclude-editable"],
                          check=True, capture_output=True, text=True).stdout
    lines = sorted((line for line in text.splitlines() if line and not line.startswith("-e ")), key=str.lower)
    return HEADER.format(python=".".join(map(str, sys.version_info[:2]))) + "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    path = LOCK
    if argv[:1] == ["--lock"]:
        path, argv = Path(argv[1]), argv[2:]
    command = argv[0] if argv else "check"
    if command == "write":
        path.write_text(freeze())
        print(f"wrote {path} ({len(read_lock(path.read_text()))} packages)")
        return 0
    try:
        lock = read_lock(path.read_text())
    except ValueError as e:
        print(f"{path}: {e}", file=sys.stderr)
        return 2
    if command == "pins":
        missing = [n for n in argv[1:] if normalize(n) not in lock]
        if missing:
            print(f"not in {path}: {missing}", file=sys.stderr)
            return 1
        print("\n".join(f"{n}=={lock[normalize(n)]}" for n in argv[1:]))
        return 0
    if command != "check":
        print(f"unknown command {command!r}; valid: check, write, pins", file=sys.stderr)
        return 2
    have = installed()
    diff = differences(lock, have, os.environ.get("TORCH_VERSION"))
    shown = ", ".join(f"{n} {have[n]}" for n in SHOWN if n in have)
    if diff:
        print(f"installed versions differ from {path} ({len(diff)}):\n  " + "\n  ".join(diff), file=sys.stderr)
        print("make clean && make install reinstalls the locked versions; make lock records these instead.", file=sys.stderr)
        return 1
    print(f"{len(have)} packages as locked in {path}, Python {sys.version.split()[0]}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
