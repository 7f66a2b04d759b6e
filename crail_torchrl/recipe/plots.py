"""Figures of training runs, like the paper's Figures 4 to 7, and a summary table.

Read top to bottom; ``recipes/plot.py`` runs :func:`main`, and the training loop
calls :func:`plot_runs` at the end of a run. It reads the run folders that
``recipes/train.py`` writes, by the names of :mod:`crail_torchrl.recipe.logs`::

    <run_dir>/run.json                              label, task_id, seed, modules, ...
    <run_dir>/config.yaml                           (optional) eval.episodes gives N
    <run_dir>/logs/scalars/eval/<module>/return.csv mean eval return of a module acting alone
    <run_dir>/logs/scalars/eval/mixture/return.csv  the same for the mixture policy
    <run_dir>/logs/scalars/weights/<module>.csv     mean mixing weight alpha_i of a collector batch
    <run_dir>/logs/scalars/train/mass_scale.csv     (optional) the frame of the mass change (Sec. 4.2)

Every CSV is torchrl's ``CSVLogger`` format: lines ``step,value`` with no
header, ``step`` counted in environment frames. ``recipes/train.py`` writes
them whatever its ``logger.backend`` (csv, tensorboard or wandb), so the
figures of a run do not depend on the logger it used.

Usage::

    python recipes/plot.py runs/ --out figures/            # every run.json below runs/
    python recipes/plot.py runs/crail_* runs/single_* --out figures/ --smooth 5 --band std

Runs whose ``run.json`` share ``(label, task_id)`` are seeds of one
configuration. Each seed's curve is (optionally) smoothed by a trailing
moving average of ``--smooth`` points, then all seeds are linearly
interpolated onto one frame grid, the union of their logged frames inside
the frame range they all share (no extrapolation: the pooled curve ends
where the shortest seed ends). The line is the mean over seeds, the band
the min-max (``--band minmax``, default) or mean +- std (``--band std``,
population std) over seeds; a single seed is just a line.

Figures written into ``--out`` (each path is printed):

1. ``learning_curves_<task_id>.png`` (Fig. 4): one line per configuration,
   the mixture's eval return, or for a one-module configuration (a
   baseline trained alone) that module's eval return. With several tasks,
   also ``learning_curves.png`` with one panel per task.
2. ``modules_<label>_<task_id>.png`` (Fig. 6A, 7A): every module's eval
   return and the mixture's, for each configuration with two or more modules.
3. ``weights_<label>_<task_id>.png`` (Fig. 5, 6B, 7B): the mixing weights of
   every module (lines with bands, or ``--weights-style stack``).
4. ``summary_<task_id>.csv``: one row per configuration, computed on the
   unsmoothed curves; see :data:`SUMMARY_COLUMNS`.

Labels and task ids are made filename-safe (``cheetah/run`` -> ``cheetah_run``).
"""
import argparse
import csv
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from crail_torchrl.recipe.logs import (  # noqa: E402
    BASELINE_EPISODES, BASELINES_JSON, CONFIG_YAML, EVAL, MASS_SCALE, MIXTURE, MIXTURE_STOCHASTIC, RUN_JSON, WEIGHTS,
    eval_key, module_changes, scalar_csv, scalars_dir, weights_key,
)

SUMMARY_COLUMNS = [
    "label",            # configuration (run.json "label")
    "task_id",          # run.json "task_id"
    "curve",            # what was measured: "mixture", or the module of a one-module configuration
    "seeds",            # number of seeds with data
    "seed_ids",         # their run.json "seed", separated by ";"
    "frame_start",      # first frame of the range all seeds share
    "frame_end",        # last frame of that range
    "final_return",     # mean over seeds of the eval return at frame_end
    "final_return_std",  # population std over seeds at frame_end (0 for one seed)
    "auc_mean_return",  # trapezoid area under the mean curve / (frame_end - frame_start): mean return over training
]
BANDS = {"minmax": "min-max over seeds", "std": "mean \u00b1 std over seeds"}
X_LABEL = "environment frames"


def warn(message: str) -> None:
    print(f"plot.py: warning: {message}", file=sys.stderr)


class NoDataError(ValueError):
    """Raised when the given folders hold no run, or no run holds any scalar to plot."""


# ----------------------------------------------------------------------------- reading
_CSV_CACHE: dict[str, tuple[tuple[int, int], tuple[np.ndarray, np.ndarray]]] = {}  # path -> (mtime, size), data


def read_scalar_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of a ``step,value`` CSV; empty arrays if the file is missing.

    Lines that do not parse (a header, garbage, a non-finite value) are
    skipped, and so is a last line without its newline: the logger writes a
    whole line and its ``\\n`` at once, so that line is still being written.
    A run resumed from a checkpoint appends frames it had logged before: a
    step not above the previous one drops the earlier rows from that step on
    (the rewrite wins), so steps come out strictly increasing.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "r.csv")
    >>> _ = open(p, "w").write("step,value\\n0,1.0\\n10,2.0\\n20,9.0\\n10,3.0\\n20,4\\n30,5")
    >>> read_scalar_csv(p)
    (array([ 0., 10., 20.]), array([1., 3., 4.]))
    """
    path = Path(path)
    if not path.is_file():
        return np.empty(0), np.empty(0)
    stat = path.stat()
    key, stamp = str(path.resolve()), (stat.st_mtime_ns, stat.st_size)
    if key in _CSV_CACHE and _CSV_CACHE[key][0] == stamp:
        return _CSV_CACHE[key][1]
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    if not text.endswith("\n"):
        lines = lines[:-1]  # partial last line (or an empty file)
    steps: list[float] = []
    values: list[float] = []
    for line in lines:
        parts = line.strip().split(",")
        if len(parts) != 2:
            continue
        try:
            step, value = float(parts[0]), float(parts[1])
        except ValueError:
            continue
        if not (math.isfinite(step) and math.isfinite(value)):
            continue
        while steps and steps[-1] >= step:  # resumed run: rows logged again replace the old ones
            steps.pop()
            values.pop()
        steps.append(step)
        values.append(value)
    out = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    for array in out:
        array.flags.writeable = False  # shared through the cache
    _CSV_CACHE[key] = (stamp, out)
    return out


@dataclass
class Run:
    """One run folder: its ``run.json`` and where its scalars are."""

    run_dir: Path
    label: str
    task_id: str
    seed: object
    modules: list[str]
    meta: dict = field(default_factory=dict)
    eval_episodes: int | None = None

    @property
    def scalars(self) -> Path:
        return scalars_dir(self.run_dir)

    def eval_csv(self, name: str) -> Path:
        return scalar_csv(self.run_dir, eval_key(name))

    def weight_csv(self, module: str) -> Path:
        return scalar_csv(self.run_dir, weights_key(module))

    def found_modules(self) -> list[str]:
        """run.json's modules, then any other module that has eval or weight files."""
        names = list(self.modules)
        eval_dir, weight_dir = self.scalars / EVAL, self.scalars / WEIGHTS
        extra = [p.name for p in sorted(eval_dir.glob("*")) if self.eval_csv(p.name).is_file()]
        extra += [p.stem for p in sorted(weight_dir.glob("*.csv"))]
        for name in extra:
            if name not in (MIXTURE, MIXTURE_STOCHASTIC) and name not in names:
                names.append(name)
        return names

    def baselines(self) -> dict[str, float]:
        """``baselines.json`` (the recipe's zero-action and random returns, without their episode count), or nothing."""
        path = self.run_dir / BASELINES_JSON
        try:
            data = json.loads(path.read_text()) if path.is_file() else {}
        except (OSError, json.JSONDecodeError):
            warn(f"cannot read {path}; no baselines drawn for this run")
            return {}
        return {str(k): float(v) for k, v in data.items() if isinstance(v, (int, float)) and k != BASELINE_EPISODES}

    def mass_change_frame(self) -> float | None:
        steps, _ = read_scalar_csv(scalar_csv(self.run_dir, MASS_SCALE))
        return float(steps[0]) if len(steps) else None

    def has_data(self) -> bool:
        names = [MIXTURE] + self.found_modules()
        return any(len(read_scalar_csv(self.eval_csv(n))[0]) for n in names) or any(
            len(read_scalar_csv(self.weight_csv(n))[0]) for n in names
        )


def _eval_episodes_of(run_dir: Path, meta: dict) -> int | None:
    """N of "mean of N episodes": run.json "eval_episodes", else config.yaml eval.episodes."""
    if isinstance(meta.get("eval_episodes"), int):
        return meta["eval_episodes"]
    config = run_dir / CONFIG_YAML
    if not config.is_file():
        return None
    try:
        import yaml

        episodes = (yaml.safe_load(config.read_text()) or {}).get("eval", {}).get("episodes")
    except Exception:  # no PyYAML, or a file we cannot read: N stays unknown
        return None
    return episodes if isinstance(episodes, int) else None


def load_run(run_json: str | Path) -> Run:
    """Reads ``run.json``; raises a ``ValueError`` naming the file if it is unusable."""
    run_json = Path(run_json)
    try:
        meta = json.loads(run_json.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read {run_json}: {err}") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{run_json} is not a JSON object")
    run_dir = run_json.parent
    label = meta.get("label") or meta.get("experiment") or run_dir.name
    task_id = meta.get("task_id") or meta.get("task")
    if not task_id:
        raise ValueError(f"{run_json} has no 'task_id' (nor 'task')")
    modules = meta.get("modules") or []
    return Run(run_dir, str(label), str(task_id), meta.get("seed"), [str(m) for m in modules], meta,
               _eval_episodes_of(run_dir, meta))


def find_runs(paths) -> list[Run]:
    """Every run below the given folders (a run folder, or any parent of run folders).

    Raises ``FileNotFoundError`` naming the first path that does not exist or
    holds no ``run.json`` at any depth. A run reached twice is loaded once.
    """
    runs: list[Run] = []
    seen: set[Path] = set()
    for path in map(Path, paths):
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist")
        if path.is_file() and path.name == RUN_JSON:
            found = [path]
        elif path.is_dir():
            found = [path / RUN_JSON] if (path / RUN_JSON).is_file() else sorted(path.rglob(RUN_JSON))
        else:
            found = []
        if not found:
            raise FileNotFoundError(f"no run.json in {path} nor in any folder below it: is it a run folder?")
        for run_json in found:
            key = run_json.resolve()
            if key not in seen:
                seen.add(key)
                runs.append(load_run(run_json))
    return runs


def group_runs(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """``{(label, task_id): [runs]}``: the seeds of each configuration, multi-module labels first."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.label, run.task_id), []).append(run)
    for (label, task_id), members in groups.items():
        seeds = [r.seed for r in members]
        if len(set(map(repr, seeds))) < len(seeds):
            warn(f"{label} on {task_id}: several runs share a seed ({seeds}); all are pooled")
    return dict(sorted(groups.items(), key=lambda kv: (len(group_modules(kv[1])) == 1, kv[0][1], kv[0][0])))


def group_modules(runs: list[Run]) -> list[str]:
    """The modules of a configuration, in run.json order, over all its seeds."""
    names: list[str] = []
    for run in runs:
        for name in run.found_modules():
            if name not in names:
                names.append(name)
    return names


def main_curve(runs: list[Run]) -> str:
    """The curve a configuration is judged by: the mixture, or the module of a one-module run."""
    modules = group_modules(runs)
    if len(modules) == 1 and any(len(read_scalar_csv(r.eval_csv(modules[0]))[0]) for r in runs):
        return modules[0]
    return MIXTURE


# ----------------------------------------------------------------------------- seeds -> one curve
def moving_average(values: np.ndarray, k: int) -> np.ndarray:
    """Trailing mean over ``k`` points (fewer at the start); same length.

    >>> moving_average(np.array([0., 2., 4., 6.]), 2)
    array([0., 1., 3., 5.])
    """
    values = np.asarray(values, dtype=float)
    if k <= 1 or len(values) == 0:
        return values
    csum = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - k, 0)
    return (csum[idx] - csum[lo]) / (idx - lo)


@dataclass
class Pooled:
    """Seeds of one curve on a common frame grid."""

    frames: np.ndarray
    per_seed: np.ndarray  # [seeds, frames]
    band: str = "minmax"

    @property
    def seeds(self) -> int:
        return self.per_seed.shape[0]

    @property
    def mean(self) -> np.ndarray:
        return self.per_seed.mean(0)

    @property
    def low_high(self) -> tuple[np.ndarray, np.ndarray]:
        if self.band == "std":
            std = self.per_seed.std(0)
            return self.mean - std, self.mean + std
        return self.per_seed.min(0), self.per_seed.max(0)


def pool_seeds(curves, band: str = "minmax", smooth: int = 1, max_frames: float | None = None) -> Pooled | None:
    """Aligns ``[(steps, values), ...]`` (one per seed) on a common grid; ``None`` if no seed has data.

    Seeds without data are left out. Raises ``ValueError`` if the seeds
    share no frame range.

    >>> p = pool_seeds([(np.array([0., 10.]), np.array([0., 10.])),
    ...                 (np.array([0., 5., 20.]), np.array([2., 7., 22.]))])
    >>> p.frames, p.mean
    (array([ 0.,  5., 10.]), array([ 1.,  6., 11.]))
    """
    kept = []
    for steps, values in curves:
        steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
        if max_frames is not None:
            steps, values = steps[steps <= max_frames], values[steps <= max_frames]
        if len(steps):
            kept.append((steps, moving_average(values, smooth)))
    if not kept:
        return None
    start, end = max(s[0] for s, _ in kept), min(s[-1] for s, _ in kept)
    if start > end:
        spans = ", ".join(f"[{s[0]:g}, {s[-1]:g}]" for s, _ in kept)
        raise ValueError(f"the seeds share no frame range (their frames: {spans})")
    grid = np.unique(np.concatenate([s[(s >= start) & (s <= end)] for s, _ in kept]))
    return Pooled(grid, np.stack([np.interp(grid, s, v) for s, v in kept]), band)


def auc_mean(frames: np.ndarray, values: np.ndarray) -> float:
    """Trapezoid area under ``values`` over ``frames``, divided by the frame span.

    That is the mean value over training; for a single point, the point.

    >>> auc_mean(np.array([0., 10.]), np.array([0., 10.]))
    5.0
    """
    if len(frames) == 1:
        return float(values[0])
    area = np.sum((values[1:] + values[:-1]) / 2 * np.diff(frames))
    return float(area / (frames[-1] - frames[0]))


def _pool(runs: list[Run], what: str, kind: str = "eval", **options) -> Pooled | None:
    """Pools one curve of a configuration (``kind`` "eval" or "weights"); warns instead of raising."""
    files = [r.eval_csv(what) if kind == "eval" else r.weight_csv(what) for r in runs]
    try:
        return pool_seeds([read_scalar_csv(f) for f in files], **options)
    except ValueError as err:
        warn(f"{runs[0].label} on {runs[0].task_id}, {kind} {what}: {err}; left out")
        return None


# ----------------------------------------------------------------------------- summary
def at_columns(at=()) -> list[str]:
    """The summary's columns for the returns at fixed frames: mean and population std over seeds.

    >>> at_columns([2000, 4000.0])
    ['return_at_2000', 'return_at_2000_std', 'return_at_4000', 'return_at_4000_std']
    """
    return [c for f in at for c in (f"return_at_{f:g}", f"return_at_{f:g}_std")]


def summarize(groups: dict[tuple[str, str], list[Run]], max_frames: float | None = None, at=()) -> list[dict]:
    """One row per configuration (columns :data:`SUMMARY_COLUMNS`, then :func:`at_columns`), on
    unsmoothed curves. The return at a frame of ``at`` is each seed's, linearly interpolated between its
    evaluations; empty where that frame is outside the range all seeds share."""
    rows = []
    for (label, task_id), runs in groups.items():
        curve = main_curve(runs)
        pooled = _pool(runs, curve, max_frames=max_frames)
        if pooled is None:
            continue
        with_data = [r for r in runs if len(read_scalar_csv(r.eval_csv(curve))[0])]
        final = pooled.per_seed[:, -1]
        rows.append({
            "label": label, "task_id": task_id, "curve": curve, "seeds": pooled.seeds,
            "seed_ids": ";".join(str(r.seed) for r in with_data),
            "frame_start": f"{pooled.frames[0]:g}", "frame_end": f"{pooled.frames[-1]:g}",
            "final_return": f"{final.mean():.6g}", "final_return_std": f"{final.std():.6g}",
            "auc_mean_return": f"{auc_mean(pooled.frames, pooled.mean):.6g}",
        })
        for frame in at:
            inside = pooled.frames[0] <= frame <= pooled.frames[-1]
            values = np.array([np.interp(frame, pooled.frames, seed) for seed in pooled.per_seed]) if inside else None
            rows[-1][f"return_at_{frame:g}"] = "" if values is None else f"{values.mean():.6g}"
            rows[-1][f"return_at_{frame:g}_std"] = "" if values is None else f"{values.std():.6g}"
    return rows


def write_summary(rows: list[dict], path: str | Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS + [c for c in (rows[0] if rows else {}) if c not in SUMMARY_COLUMNS])
        writer.writeheader()
        writer.writerows(rows)
    return path


# ----------------------------------------------------------------------------- plotting helpers
class Palette:
    """One colour per name, the same in every figure of one call."""

    def __init__(self):
        self.colors: dict[str, tuple] = {}
        self.cycle = list(plt.get_cmap("tab10").colors) + list(plt.get_cmap("Dark2").colors)

    def __call__(self, name: str):
        if name == MIXTURE:
            return "black"
        if name not in self.colors:
            self.colors[name] = self.cycle[len(self.colors) % len(self.cycle)]
        return self.colors[name]


def safe_name(name: str) -> str:
    """A filename-safe form of a label or task id.

    >>> safe_name("single_sac-nn"), safe_name("cheetah/run"), safe_name("single:sac_rbf")
    ('single_sac-nn', 'cheetah_run', 'single_sac_rbf')
    """
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "unnamed"


def return_label(runs: list[Run], eval_episodes: int | None = None) -> str:
    if eval_episodes is None:
        found = {r.eval_episodes for r in runs}
        eval_episodes = found.pop() if len(found) == 1 else None
    n = "N" if eval_episodes is None else str(eval_episodes)
    return f"evaluation return (mean of {n} episode{'' if n == '1' else 's'})"


def _seeds_text(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def draw(ax, pooled: Pooled, label: str, color, linewidth: float = 1.5, linestyle: str = "-") -> None:
    """The mean line (a marker for a single point) and, for several seeds, the band."""
    marker = "o" if len(pooled.frames) == 1 else None
    ax.plot(pooled.frames, pooled.mean, label=label, color=color, lw=linewidth, ls=linestyle, marker=marker)
    if pooled.seeds > 1:
        low, high = pooled.low_high
        ax.fill_between(pooled.frames, low, high, color=color, alpha=0.2, lw=0)


def _mark_mass_change(ax, runs: list[Run]) -> None:
    frames = sorted({f for f in (r.mass_change_frame() for r in runs) if f is not None})
    for i, frame in enumerate(frames):
        ax.axvline(frame, color="grey", ls=":", lw=1, label="body mass changed" if i == 0 else None)


def _mark_module_changes(ax, runs: list[Run]) -> None:
    """Vertical lines where the set of modules changed (``logs/module_set.csv``), in one run of the group."""
    if len(runs) != 1:
        return  # each seed changes its set at its own frames
    frames = sorted({frame for frame, *_ in module_changes(runs[0].run_dir)})
    for i, frame in enumerate(frames):
        ax.axvline(frame, color="grey", ls="--", lw=0.8, alpha=0.7, label="set of modules changed" if i == 0 else None)


def _mark_baselines(ax, runs: list[Run]) -> None:
    """Horizontal lines at the baselines' returns, averaged over the runs that have them."""
    found: dict[str, list[float]] = {}
    for run in runs:
        for name, value in run.baselines().items():
            found.setdefault(name, []).append(value)
    for (name, values), ls in zip(sorted(found.items()), (":", "-.", "--")):
        ax.axhline(float(np.mean(values)), color="black", ls=ls, lw=1, alpha=0.7, label=f"{name} ({np.mean(values):.0f})")


def _finish(ax, ylabel: str, title: str) -> None:
    ax.set_xlabel(X_LABEL)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _save(fig, path: Path, dpi: int) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    print(path)
    return path


def _band_note(band: str) -> str:
    return f"mean over seeds, shaded: {BANDS[band]}"


# ----------------------------------------------------------------------------- figures
def draw_learning_curves(ax, groups: dict[tuple[str, str], list[Run]], task_id: str, palette: Palette,
                         band="minmax", smooth=1, max_frames=None, eval_episodes=None) -> bool:
    """Fig. 4 on one axis: each configuration's main curve on ``task_id``. False if nothing was drawn."""
    drawn, all_runs = False, []
    for (label, task), runs in groups.items():
        if task != task_id:
            continue
        all_runs += runs
        curve = main_curve(runs)
        pooled = _pool(runs, curve, band=band, smooth=smooth, max_frames=max_frames)
        if pooled is None:
            warn(f"{label} on {task_id}: no eval/{curve}/return.csv with data; not in the learning curves")
            continue
        multi = curve == MIXTURE
        color = palette(label if multi else curve)
        draw(ax, pooled, f"{label} ({_seeds_text(pooled.seeds)})", color,
             linewidth=2.0 if multi else 1.3, linestyle="-" if multi else "--")
        drawn = True
    if drawn:
        _mark_mass_change(ax, all_runs)
        _mark_baselines(ax, all_runs)
        _finish(ax, return_label(all_runs, eval_episodes), f"{task_id}\n({_band_note(band)})")
    return drawn


def plot_learning_curves(groups, task_id: str, out_dir: Path, palette: Palette | None = None, dpi=120,
                         **options) -> Path | None:
    """``learning_curves_<task_id>.png``; ``None`` (with a warning) if no configuration has data."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if not draw_learning_curves(ax, groups, task_id, palette or Palette(), **options):
        plt.close(fig)
        return None
    return _save(fig, Path(out_dir) / f"learning_curves_{safe_name(task_id)}.png", dpi)


def plot_learning_curves_all(groups, task_ids: list[str], out_dir: Path, palette: Palette | None = None,
                             dpi=120, **options) -> Path | None:
    """``learning_curves.png``: one panel per task."""
    cols = min(len(task_ids), 2)
    rows = math.ceil(len(task_ids) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 4.3 * rows), squeeze=False)
    palette = palette or Palette()
    drawn = [draw_learning_curves(ax, groups, t, palette, **options) for ax, t in zip(axes.flat, task_ids)]
    for ax in axes.flat[len(task_ids):]:
        ax.set_visible(False)
    if not any(drawn):
        plt.close(fig)
        return None
    return _save(fig, Path(out_dir) / "learning_curves.png", dpi)


def plot_modules(runs: list[Run], out_dir: Path, palette: Palette | None = None, band="minmax", smooth=1,
                 max_frames=None, eval_episodes=None, dpi=120) -> Path | None:
    """``modules_<label>_<task_id>.png`` (Fig. 6A, 7A): each module alone, and the mixture."""
    palette = palette or Palette()
    label, task_id = runs[0].label, runs[0].task_id
    fig, ax = plt.subplots(figsize=(7, 4.5))
    drawn, seeds = False, 0
    for name in group_modules(runs) + [MIXTURE, MIXTURE_STOCHASTIC]:
        pooled = _pool(runs, name, band=band, smooth=smooth, max_frames=max_frames)
        if pooled is None:
            continue
        is_mix = name in (MIXTURE, MIXTURE_STOCHASTIC)
        title = {MIXTURE: f"mixture, greedy ({label})", MIXTURE_STOCHASTIC: f"mixture, stochastic ({label})"}.get(name, name)
        draw(ax, pooled, title, palette(name), linewidth=2.2 if is_mix else 1.3)
        drawn, seeds = True, max(seeds, pooled.seeds)
    if not drawn:
        plt.close(fig)
        warn(f"{label} on {task_id}: no eval returns; no modules figure")
        return None
    _mark_mass_change(ax, runs)
    _mark_baselines(ax, runs)
    note = _band_note(band) if seeds > 1 else "1 seed"
    _finish(ax, return_label(runs, eval_episodes), f"{label} on {task_id}: each module acting alone\n({note})")
    return _save(fig, Path(out_dir) / f"modules_{safe_name(label)}_{safe_name(task_id)}.png", dpi)


def plot_weights(runs: list[Run], out_dir: Path, palette: Palette | None = None, band="minmax", smooth=1,
                 max_frames=None, style="lines", dpi=120) -> Path | None:
    """``weights_<label>_<task_id>.png`` (Fig. 5, 6B, 7B): mean mixing weight of each module."""
    palette = palette or Palette()
    label, task_id = runs[0].label, runs[0].task_id
    pooled = {}
    for name in group_modules(runs):
        p = _pool(runs, name, kind="weights", band=band, smooth=smooth, max_frames=max_frames)
        if p is not None:
            pooled[name] = p
    if not pooled:
        warn(f"{label} on {task_id}: no weights/<module>.csv with data; no weights figure")
        return None
    missing = [n for n in group_modules(runs) if n not in pooled]
    if missing:
        warn(f"{label} on {task_id}: no mixing weights for {missing}")
    # the weights of one batch sum to 1: check it on a grid common to all modules
    start = max(p.frames[0] for p in pooled.values())
    end = min(p.frames[-1] for p in pooled.values())
    grid = np.unique(np.concatenate([p.frames[(p.frames >= start) & (p.frames <= end)] for p in pooled.values()]))
    means = {n: np.interp(grid, p.frames, p.mean) for n, p in pooled.items()}
    if len(grid):
        total = np.sum(list(means.values()), axis=0)
        if np.max(np.abs(total - 1)) > 1e-2:
            warn(f"{label} on {task_id}: the mixing weights sum to {total.min():.3g}..{total.max():.3g}, not 1")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    seeds = max(p.seeds for p in pooled.values())
    if style == "stack" and len(grid):
        ax.stackplot(grid, list(means.values()), labels=list(means), colors=[palette(n) for n in means], alpha=0.85)
        note = "mean over seeds, stacked" if seeds > 1 else "1 seed, stacked"
    else:
        for name, p in pooled.items():
            draw(ax, p, name, palette(name))
        note = _band_note(band) if seeds > 1 else "1 seed"
    ax.set_ylim(-0.02, 1.02)
    _mark_mass_change(ax, runs)
    _mark_module_changes(ax, runs)
    _finish(ax, "mixing weight", f"{label} on {task_id}: mixing weights\n({note})")
    return _save(fig, Path(out_dir) / f"weights_{safe_name(label)}_{safe_name(task_id)}.png", dpi)


# ----------------------------------------------------------------------------- all of it
def plot_runs(paths, out_dir, smooth: int = 1, band: str = "minmax", weights_style: str = "lines",
              max_frames: float | None = None, eval_episodes: int | None = None, dpi: int = 120,
              at=()) -> list[Path]:
    """Every figure and summary of the runs found in ``paths``; returns the files written.
    ``at``: frames at which the summary also gives the return (mean and std over seeds).

    Raises ``FileNotFoundError`` for a path with no ``run.json``, and
    :class:`NoDataError` if no run has any eval return nor mixing weight.
    """
    if smooth < 1:
        raise ValueError(f"smooth must be >= 1, got {smooth}")
    if band not in BANDS:
        raise ValueError(f"band must be one of {list(BANDS)}, got {band!r}")
    runs = find_runs(paths)
    with_data = [r for r in runs if r.has_data()]
    for run in runs:
        if run not in with_data:
            warn(f"{run.run_dir}: no eval returns nor mixing weights under {run.scalars}; left out")
    if not with_data:
        folders = ", ".join(str(r.scalars) for r in runs)
        raise NoDataError(f"no scalars to plot: no eval/<module>/return.csv nor weights/<module>.csv with a "
                          f"complete line in {folders} (has training logged its first batch?)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_runs(with_data)
    palette = Palette()
    for runs_ in groups.values():  # fix the colours: configurations first, then modules
        if main_curve(runs_) == MIXTURE:
            palette(runs_[0].label)
    for runs_ in groups.values():
        for name in group_modules(runs_):
            palette(name)
    curve_options = dict(band=band, smooth=smooth, max_frames=max_frames)
    task_ids = list(dict.fromkeys(task for _, task in groups))
    written: list[Path | None] = []
    for task_id in task_ids:
        written.append(plot_learning_curves(groups, task_id, out_dir, palette, dpi=dpi,
                                            eval_episodes=eval_episodes, **curve_options))
    if len(task_ids) > 1:
        written.append(plot_learning_curves_all(groups, task_ids, out_dir, palette, dpi=dpi,
                                                eval_episodes=eval_episodes, **curve_options))
    for runs_ in groups.values():
        if len(group_modules(runs_)) < 2:
            continue  # a module trained alone: its curve is in the learning curves, its weight is 1
        written.append(plot_modules(runs_, out_dir, palette, eval_episodes=eval_episodes, dpi=dpi, **curve_options))
        written.append(plot_weights(runs_, out_dir, palette, style=weights_style, dpi=dpi, **curve_options))
    rows = summarize(groups, max_frames=max_frames, at=at)
    for task_id in task_ids:
        task_rows = [row for row in rows if row["task_id"] == task_id]
        if task_rows:
            path = write_summary(task_rows, out_dir / f"summary_{safe_name(task_id)}.csv")
            print(path)
            written.append(path)
    return [p for p in written if p is not None]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="PNG figures (learning curves, per-module curves, mixing weights) and a summary CSV "
                    "of run folders written by recipes/train.py.")
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR",
                        help="run folders (holding run.json), or folders to search for run.json recursively")
    parser.add_argument("--out", required=True, metavar="OUT_DIR", help="folder for the PNGs and summary CSVs")
    parser.add_argument("--smooth", type=int, default=1, metavar="K",
                        help="trailing moving average over K logged points of each seed (default 1: none); "
                             "the summary is always unsmoothed")
    parser.add_argument("--band", choices=list(BANDS), default="minmax",
                        help="shaded band over seeds: min-max or mean +- std (default minmax)")
    parser.add_argument("--weights-style", choices=["lines", "stack"], default="lines",
                        help="mixing weights as lines with bands, or a stacked area of the seed means")
    parser.add_argument("--max-frames", type=float, default=None,
                        help="ignore frames beyond this (compare configurations at one budget)")
    parser.add_argument("--eval-episodes", type=int, default=None, metavar="N",
                        help="N in the y label (default: from the runs' config.yaml eval.episodes)")
    parser.add_argument("--at", type=float, nargs="+", default=[], metavar="FRAME",
                        help="the summary also gives each configuration's return at these frames (mean and std "
                             "over seeds: return_at_<FRAME>, return_at_<FRAME>_std)")
    parser.add_argument("--dpi", type=int, default=120)
    args = parser.parse_args(argv)
    if args.smooth < 1:
        parser.error(f"--smooth must be >= 1, got {args.smooth}")
    return args


def main(argv=None) -> list[Path]:
    args = parse_args(argv)
    try:
        return plot_runs(args.runs, args.out, smooth=args.smooth, band=args.band, weights_style=args.weights_style,
                         max_frames=args.max_frames, eval_episodes=args.eval_episodes, dpi=args.dpi, at=args.at)
    except (FileNotFoundError, ValueError) as err:  # NoDataError is a ValueError
        raise SystemExit(f"plot.py: error: {err}") from None


if __name__ == "__main__":
    main()
