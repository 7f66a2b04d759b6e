"""The docs run as written: every Python block of docs/*.md, every shell command of README.md and
docs/*.md (recipe overrides composed and checked, script flags known to the script), every --help.
(README.md's Python blocks: tests/test_readme.py.)"""
import ast
import importlib
import json
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from help_texts import SUBPARSERS
from hydra import compose, initialize_config_dir

import crail_torchrl.recipe as recipe
from crail_torchrl.recipe.sweeps import without_hydra

# under pytest-xdist (make test) this file's tests share one worker, which runs the scripts' --help once
pytestmark = pytest.mark.xdist_group("docs")

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", *DOCS]
SCRIPTS = sorted(p for folder in ("recipes", "bench") for p in (ROOT / folder).glob("*.py")
                 if 'if __name__ == "__main__"' in p.read_text())
COMMAND = re.compile(r"((?:[A-Z][A-Z0-9_]*=\S+ )*(?:\.venv/bin/)?python (?:recipes|bench)/[\w./-]+\.py[^`\n]*)")


def python_blocks(page: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", page.read_text(), re.S)


def shell_commands(page: Path) -> list[str]:
    """Commands in fenced or indented blocks and in inline code; trailing comments dropped."""
    out = []
    for line in page.read_text().splitlines():
        for match in COMMAND.findall(line):
            command = match.split("  #")[0].split(" # ")[0].strip().rstrip("`")
            out.append(command)
    return out


def make_targets(page: Path) -> list[str]:
    return re.findall(r"^make (\w+)", "\n".join(re.findall(r"```bash\n(.*?)```", page.read_text(), re.S)), re.M)


_help_texts: dict[str, dict] = {}


def script_help(*args: str) -> str:
    """``python <script> [<subcommand>] --help``; every script's texts come from one interpreter
    (tests/help_texts.py), which imports torch, torchrl and MuJoCo once for all of them."""
    if not _help_texts:
        names = [str(p.relative_to(ROOT)) for p in SCRIPTS]
        with tempfile.TemporaryDirectory() as folder:
            out = Path(folder) / "help.json"
            run = subprocess.run([sys.executable, str(ROOT / "tests" / "help_texts.py"), str(out), *names],
                                 capture_output=True, text=True, cwd=ROOT, timeout=600)
            assert run.returncode == 0, f"tests/help_texts.py failed:\n{run.stderr[-2000:]}"
            _help_texts.update(json.loads(out.read_text()))
    key = " ".join(args)
    assert key in _help_texts, f"{key} is not a script or subcommand with a --help: {sorted(_help_texts)}"
    text = _help_texts[key]
    assert text["code"] == 0, f"{key} --help failed:\n{text['err'][-2000:]}"
    return text["out"]


def imported_names(code: str) -> list[tuple[str, str]]:
    """``(module, name)`` for every ``from crail_torchrl... import name`` of a block."""
    return [(node.module, alias.name) for node in ast.walk(ast.parse(code))
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("crail_torchrl") for alias in node.names]


@pytest.mark.parametrize("page", [p for p in DOCS if python_blocks(p)], ids=lambda p: p.name)
def test_python_blocks_run(page, tmp_path, monkeypatch):
    """Every block runs, in order, and uses the public API only: each name it imports from crail_torchrl is in
    that module's ``__all__`` (where it has one), so the docs show what the package exports."""
    monkeypatch.chdir(tmp_path)  # whatever a block writes stays out of the repo
    namespace = {}
    private = []
    for code in python_blocks(page):
        exec(compile(code, str(page), "exec"), namespace)
        for module, name in imported_names(code):
            public = getattr(importlib.import_module(module), "__all__", None)
            if public is not None and name not in public:
                private.append(f"{module}.{name}")
    assert not private, f"{page.name} imports names that their modules do not export (__all__): {private}"


ALL_COMMANDS = sorted({(page.name, c) for page in PAGES for c in shell_commands(page)})


def test_the_docs_hold_commands():
    names = {next(w for w in c.split() if w.endswith(".py")) for _, c in ALL_COMMANDS}
    assert {"recipes/train.py", "recipes/plot.py"} <= names and len(ALL_COMMANDS) > 20


@pytest.mark.parametrize("page,command", ALL_COMMANDS, ids=[f"{p}:{c[:60]}" for p, c in ALL_COMMANDS])
def test_shell_commands_compose(page, command, tmp_path, monkeypatch):
    words = shlex.split(command.replace("<", "'<").replace(">", ">'"))
    while re.fullmatch(r"[A-Z][A-Z0-9_]*=\S*", words[0]):  # the command's environment
        monkeypatch.setenv(*words.pop(0).split("=", 1))
    script, args = words[1], words[2:]
    if script == "recipes/train.py":  # hydra: the config composes with these overrides and passes every check
        if "-m" in args:  # a sweep: each of its first values, hydra's own settings composed too
            args = [a.split(",")[0] if "=" in a and "[" not in a else a for a in args if a != "-m"]
        with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
            cfg = compose("config", overrides=[*args, f"run_dir={tmp_path / 'run'}"], return_hydra_config=True)
        recipe.preflight(without_hydra(cfg))
        return
    help_args = (script,)
    text = script_help(script)
    subcommands = SUBPARSERS.search(text)
    if subcommands and args and args[0] in subcommands.group(1).split(","):
        help_args = (script, args[0])
        text = script_help(*help_args)
    unknown = [a.split("=")[0] for a in args if a.startswith("--") and a.split("=")[0] not in text]
    assert not unknown, f"{command}: {unknown} are not options of {' '.join(help_args)}"


@pytest.mark.parametrize("page", [p for p in PAGES if make_targets(p)], ids=lambda p: p.name)
def test_make_targets_exist(page):
    makefile = (ROOT / "Makefile").read_text()
    for target in make_targets(page):
        assert re.search(rf"^{target}:", makefile, re.M), f"make {target} is not a Makefile target"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_script_has_a_working_help(script):
    text = script_help(str(script.relative_to(ROOT)))
    assert text.strip()
