"""Byte identity of the recipe's results: tiny runs of every experiment, and a comparison of two sets.

    python bench/recipe_identity.py /tmp/identity_before              # one tiny run of each experiment
    python bench/recipe_identity.py --compare /tmp/identity_before /tmp/identity_after

The first form runs ``recipes/train.py`` through its hydra command line, once for each
``recipes/config/experiment/*.yaml`` (crail, clis, clis_original, single, mass_change, cpg,
sac2_rbf) on gymnasium, with tiny budgets (those of ``tests/test_recipes.py``), ``threads=1`` and
``seed=0``, each in a fresh folder ``<out>/<case>``. One more case, ``crail_resume``, runs crail to
40 frames and then the same command again with ``collector.total_frames=60``, so that the resume
(checkpoint load, CSV truncation, counters) is compared too. An existing ``<out>`` is refused.

``--compare A B`` checks, for every case folder of either side:

- every CSV under ``logs/`` and ``figures/`` is byte-identical, except the wall-clock ones
  (``train/fps``, ``train/seconds``: any file whose name holds ``fps``, ``seconds`` or ``time``);
- every file under ``checkpoint/`` loaded with ``torch.load``: every tensor is ``torch.equal``, or
  holds the same bytes (a NaN buffer, such as a SAC loss's ``entropy_mean`` before its first update, is
  never ``torch.equal`` to itself), with the same dtype and shape; every other value exactly equal
  (two float NaNs are equal), key by key;
- ``checkpoint/manifest.json`` except its SHA-256 digests and sizes (they are those of the files
  compared above, which hold no timestamp but whose zip layout is torch's business),
  ``run.json`` and ``baselines.json`` exactly, and ``config.yaml`` except ``run_dir`` (the folder
  differs by construction).

It prints every difference with its path and key, and exits with status 1 on any difference.
Nondeterministic on purpose and excluded: the wall-clock CSVs above, the PNG figures (matplotlib
embeds no timestamp there, but they are pictures of the CSVs compared), ``hydra/`` and ``train.log``
(hydra's own record of the command line and log timestamps), and the TensorBoard event files
(not written: the runs use the CSV logger).

The runs import the ``crail_torchrl`` of the tree this script is in (``PYTHONPATH``), not the one the
virtualenv installed: to measure a commit, run the script of a ``git worktree`` of it.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "recipes" / "train.py"
TINY = [
    "collector.total_frames=40",
    "collector.frames_per_batch=20",
    "collector.updates_per_frame=0.1",
    "agent.rbf_fit_frames=20",
    "buffer.batch_size=16",
    "agent.seq_len=10",
    "agent.num_sequences=2",
    "eval.every_frames=20",
    "eval.episodes=1",
    "eval.max_episode_steps=10",
    "checkpoint.every_frames=20",
    "buffer.capacity=1000",
    "logger.progress=false",
    "env.backend=gymnasium",
    "threads=1",
    "seed=0",
]
# case -> the overrides of each command run in its folder, one after the other
CASES: dict[str, list[list[str]]] = {
    "crail": [["experiment=crail"]],
    "clis": [["experiment=clis"]],
    "clis_original": [["experiment=clis_original"]],
    "single": [["experiment=single", "experiment.module=sac-rbf"]],
    "mass_change": [["experiment=mass_change"]],
    "cpg": [["experiment=cpg"]],
    "sac2_rbf": [["experiment=sac2_rbf"]],
    "crail_resume": [["experiment=crail"], ["experiment=crail", "collector.total_frames=60"]],
}
WALL_CLOCK = ("fps", "seconds", "time")


def run_all(out: Path) -> None:
    if out.exists():
        raise SystemExit(f"{out} exists: choose a new folder")
    out.mkdir(parents=True)
    # this tree's crail_torchrl, whichever the virtualenv installed: run the script from a git worktree
    # of the commit to measure (``git worktree add``), the same library code on both sides
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0", PYTHONPATH=str(ROOT))
    for case, commands in CASES.items():
        run_dir = out / case
        for overrides in commands:
            cmd = [sys.executable, str(TRAIN), f"run_dir={run_dir}", *TINY, *overrides]
            start = time.perf_counter()
            done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
            (out / f"{case}.log").open("a").write(f"$ {' '.join(cmd)}\n{done.stdout}{done.stderr}\n")
            print(f"{case}: {' '.join(overrides)}: status {done.returncode}, {time.perf_counter() - start:.0f} s", flush=True)
            if done.returncode:
                raise SystemExit(f"{case} failed:\n{done.stderr[-3000:]}")


# ----------------------------------------------------------------------------- comparison
def _same_bits(a, b) -> bool:
    """Whether two tensors of one dtype and shape hold the same bytes (``torch.equal`` says no for NaN)."""
    import torch

    return torch.equal(*(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8) for t in (a, b)))


def _diff_values(a, b, where: str, out: list[str]) -> None:
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
            out.append(f"{where}: tensor against {type(b if isinstance(a, torch.Tensor) else a).__name__}")
        elif a.dtype != b.dtype or a.shape != b.shape:
            out.append(f"{where}: {a.dtype}{list(a.shape)} != {b.dtype}{list(b.shape)}")
        elif not (torch.equal(a, b) or _same_bits(a, b)):  # NaN buffers: equal when their bits are
            out.append(f"{where}: tensors differ (max abs diff {(a.double() - b.double()).abs().max().item():.3g})")
        return
    if hasattr(a, "to_dict") and hasattr(b, "to_dict") and not isinstance(a, dict):  # a TensorDict
        a, b = a.to_dict(), b.to_dict()
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=repr):
            if key not in a or key not in b:
                out.append(f"{where}[{key!r}]: only in {'B' if key not in a else 'A'}")
            else:
                _diff_values(a[key], b[key], f"{where}[{key!r}]", out)
        return
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and type(a) is type(b):
        if len(a) != len(b):
            out.append(f"{where}: length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff_values(x, y, f"{where}[{i}]", out)
        return
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    if type(a) is not type(b) or a != b:
        out.append(f"{where}: {a!r} != {b!r}")


def _files(root: Path, pattern: str) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob(pattern) if p.is_file()} if root.exists() else set()


def compare_case(a: Path, b: Path, case: str) -> list[str]:
    import torch
    from omegaconf import OmegaConf

    out: list[str] = []
    csvs = {p for p in _files(a, "*.csv") | _files(b, "*.csv")
            if p.split("/")[0] in ("logs", "figures") and not any(w in Path(p).stem for w in WALL_CLOCK)}
    for rel in sorted(csvs):
        pa, pb = a / rel, b / rel
        if not (pa.is_file() and pb.is_file()):
            out.append(f"{case}/{rel}: only in {'A' if pa.is_file() else 'B'}")
        elif pa.read_bytes() != pb.read_bytes():
            la, lb = pa.read_text().splitlines(), pb.read_text().splitlines()
            first = next((i for i, (x, y) in enumerate(zip(la, lb)) if x != y), min(len(la), len(lb)))
            out.append(f"{case}/{rel}: differs at row {first + 1}: "
                       f"{la[first] if first < len(la) else '<end>'!r} != {lb[first] if first < len(lb) else '<end>'!r}")
    pts = _files(a / "checkpoint", "*.pt") | _files(b / "checkpoint", "*.pt")
    for rel in sorted(pts):
        pa, pb = a / "checkpoint" / rel, b / "checkpoint" / rel
        if not (pa.is_file() and pb.is_file()):
            out.append(f"{case}/checkpoint/{rel}: only in {'A' if pa.is_file() else 'B'}")
            continue
        _diff_values(torch.load(pa, weights_only=False), torch.load(pb, weights_only=False), f"{case}/checkpoint/{rel}", out)
    for rel in ("run.json", "baselines.json", "checkpoint/manifest.json"):
        pa, pb = a / rel, b / rel
        if pa.is_file() != pb.is_file():
            out.append(f"{case}/{rel}: only in {'A' if pa.is_file() else 'B'}")
        elif pa.is_file():
            ja, jb = json.loads(pa.read_text()), json.loads(pb.read_text())
            if rel.endswith("manifest.json"):
                for j in (ja, jb):
                    j["files"] = sorted(j.get("files", {}))
            _diff_values(ja, jb, f"{case}/{rel}", out)
    pa, pb = a / "config.yaml", b / "config.yaml"
    if pa.is_file() != pb.is_file():
        out.append(f"{case}/config.yaml: only in {'A' if pa.is_file() else 'B'}")
    elif pa.is_file():
        ca, cb = (OmegaConf.to_container(OmegaConf.load(p)) for p in (pa, pb))
        for c in (ca, cb):
            c.pop("run_dir", None)
        _diff_values(ca, cb, f"{case}/config.yaml", out)
    return out


def compare(a: Path, b: Path) -> int:
    cases = sorted({p.name for p in a.iterdir() if p.is_dir()} | {p.name for p in b.iterdir() if p.is_dir()})
    differences: list[str] = []
    for case in cases:
        if not ((a / case).is_dir() and (b / case).is_dir()):
            differences.append(f"{case}: only in {'A' if (a / case).is_dir() else 'B'}")
            continue
        found = compare_case(a / case, b / case, case)
        differences += found
        print(f"{case}: {'identical' if not found else f'{len(found)} differences'}", flush=True)
    for line in differences:
        print(line)
    print(f"{len(cases)} cases, {len(differences)} differences")
    return 1 if differences else 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, nargs="?", help="a new folder for one tiny run of each experiment")
    p.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"), help="two such folders to compare")
    args = p.parse_args()
    if args.compare:
        sys.exit(compare(*args.compare))
    if args.out is None:
        p.error("give a folder for the runs, or --compare A B")
    run_all(args.out)


if __name__ == "__main__":
    main()
