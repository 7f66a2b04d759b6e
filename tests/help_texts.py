"""The --help text of scripts, and of each of their subcommands, from one interpreter.

    python tests/help_texts.py OUT.json recipes/train.py bench/rbf_sweep.py ...

writes to OUT.json a JSON object {"<script> [<subcommand>]": {"code": exit status, "out": stdout, "err": stderr}}.
Each script runs as ``python <script> [<subcommand>] --help`` would run it (as ``__main__``, its folder
first on ``sys.path``), but torch, torchrl and MuJoCo are imported once for all of them, not once a script.
"""
import contextlib
import io
import json
import re
import runpy
import sys
from pathlib import Path

SUBPARSERS = re.compile(r"\{([\w,-]+)\} \.\.\.")  # argparse's subcommands in a usage line: "{a,b} ..."


def help_text(script: str, *args: str) -> dict:
    out, err = io.StringIO(), io.StringIO()
    argv, path = sys.argv, list(sys.path)
    sys.argv = [script, *args, "--help"]
    sys.path[0] = str(Path(script).resolve().parent)
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(script, run_name="__main__")
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
    except Exception as error:  # noqa: BLE001 - reported to the test, which names the script
        code, err = 1, io.StringIO(f"{err.getvalue()}{type(error).__name__}: {error}")
    finally:
        sys.argv, sys.path[:] = argv, path
    return {"code": code, "out": out.getvalue(), "err": err.getvalue()}


def main(scripts: list[str]) -> dict:
    texts = {}
    for script in scripts:
        texts[script] = top = help_text(script)
        subcommands = SUBPARSERS.search(top["out"])
        for sub in subcommands.group(1).split(",") if subcommands else []:
            texts[f"{script} {sub}"] = help_text(script, sub)
    return texts


if __name__ == "__main__":
    Path(sys.argv[1]).write_text(json.dumps(main(sys.argv[2:])))
