"""bench/device_report.py, the GPU machine's report, run on the CPU with ``--tiny``: a real
HalfCheetah env, real losses, buffers and collectors, a few reps and frames of each part."""
import csv
import importlib
import importlib.metadata
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tensordict
import torch
import torchrl

from crail_torchrl.learner import PAPER_MODULES

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once
pytestmark = pytest.mark.xdist_group("device_report")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "device_report.py"
CPU_PARTS = ("peak", "updates_eager", "loop_single", "loop_six", "updates_cudagraphs")
COMPILED_PARTS = ("updates_compiled", "loop_single_compiled")


def run_report(out: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--out", str(out), *args],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One ``--tiny`` run (a budget no loaded test machine runs out of), its stdout, JSON and CSV."""
    out = tmp_path_factory.mktemp("device_report")
    proc = run_report(out, "--tiny", "--budget-s", "900")
    with (out / "device_report.csv").open() as f:
        rows = list(csv.reader(f))
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]  # a part that fails prints its traceback there
    return proc.stdout, json.loads((out / "device_report.json").read_text()), rows


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_every_part_the_cpu_can_run_ran(tiny):
    stdout, data, _ = tiny
    parts = data["parts"]
    assert list(parts) == ["machine", *CPU_PARTS, *COMPILED_PARTS]
    for part in ("machine", *CPU_PARTS):
        assert parts[part]["status"] == "done", (part, parts[part])
        assert part in data
    for part in COMPILED_PARTS:  # a compilation takes minutes on a CPU: the GPU run's
        assert parts[part] == {"status": "skipped", "reason": parts[part]["reason"]}
        assert "compiled parts are off" in parts[part]["reason"]
        assert f"== {part}" in stdout and "skipped: compiled parts are off" in stdout


def test_the_machine_is_described(tiny):
    _, data, _ = tiny
    info = data["machine"]
    assert info["device"] == "cpu" and "gpu" not in info
    assert (info["torch"], info["torchrl"], info["tensordict"]) == (torch.__version__, torchrl.__version__, tensordict.__version__)
    assert info["cpu"] and info["torch_threads"] == 1 and info["float32_matmul_precision"] == "highest"
    assert info["torchrl_extension"].startswith(("loaded", "not loaded"))


def test_the_peak_is_measured_in_the_run(tiny):
    _, data, _ = tiny
    assert set(data["peak"]) == {"float32"}  # TF32 and bfloat16 on a GPU only
    assert set(data["peak"]["float32"]) == {"256x400x300", "1024x1024x1024"}
    assert all(positive(v) for v in data["peak"]["float32"].values())


@pytest.mark.parametrize("part,modes", [("updates_eager", ["eager"]), ("updates_cudagraphs", ["eager", "cudagraphs"])])
def test_one_update_against_torchrl(tiny, part, modes):
    _, data, _ = tiny
    assert set(data[part]) == {"sac-nn", "sac2-nn256"}
    for module, r in data[part].items():
        assert r["modes"] == modes and r["errors"] == {} and r["cuda_graph_captured"] is False
        assert set(r["ms"]) == {f"{side}/{mode}" for mode in modes for side in ("torchrl", "ours")}, module
        assert all(positive(ms) for ms in r["ms"].values())
        assert all(positive(x) for x in r["speedup_same_mode"].values())
        assert all(positive(x) for x in r["speedup_vs_torchrl_eager"].values())
        assert r["speedup_same_mode"]["eager"] == pytest.approx(r["ms"]["torchrl/eager"] / r["ms"]["ours/eager"], rel=1e-2)
        assert positive(r["gflop_per_update"]["torchrl"]) and positive(r["gflop_per_update"]["ours"])
        shares = r["flop_rates"]["ours/eager"]
        assert positive(shares["gflop_s"]) and all(positive(v) for v in shares.values())
    # the paper's SAC ((400, 300), one Q and a V network) counts more FLOPs than two Qs at (256, 256)
    nn, nn256 = data[part]["sac-nn"]["gflop_per_update"], data[part]["sac2-nn256"]["gflop_per_update"]
    assert nn["torchrl"] > nn256["torchrl"]


def test_the_single_sac_loop(tiny):
    stdout, data, _ = tiny
    r = data["loop_single"]
    assert positive(r["frames_per_s"]) and positive(r["torchrl_sac_256x256_frames_per_s"])
    assert r["ours_vs_torchrl"] == pytest.approx(r["frames_per_s"] / r["torchrl_sac_256x256_frames_per_s"], rel=1e-2)
    assert r["compiled"] is False
    assert r["leanrl_h100_published"]["LeanRL compile + CUDA graphs"] == 725.0
    assert "LeanRL's SAC, published, on an H100 (not measured here)" in stdout


def test_the_six_module_loop(tiny):
    stdout, data, _ = tiny
    r = data["loop_six"]
    assert r["modules"] == list(PAPER_MODULES)
    assert positive(r["frames_per_s"]) and positive(r["torchrl_sac_400x300_frames_per_s"])
    assert positive(r["cost_vs_torchrl"]) and positive(r["cost_vs_single"])
    assert r["cost_vs_single"] == pytest.approx(data["loop_single"]["frames_per_s"] / r["frames_per_s"], rel=2e-2)
    assert "(c) six-module loop" in stdout


def test_the_csv_holds_every_figure_of_the_json(tiny):
    _, data, rows = tiny
    assert rows[0] == ["key", "value"]
    table = dict(rows[1:])
    for key in ("machine.torch", "peak.float32.256x400x300", "updates_eager.sac-nn.ms.ours/eager",
                "loop_single.frames_per_s", "loop_six.cost_vs_single", "parts.loop_six.status", "elapsed_s"):
        assert key in table, key
    assert float(table["loop_six.frames_per_s"]) == data["loop_six"]["frames_per_s"]


def test_a_short_budget_skips_the_parts_with_a_note(tmp_path):
    proc = run_report(tmp_path, "--tiny", "--budget-s", "1")  # spent by the imports
    data = json.loads((tmp_path / "device_report.json").read_text())
    assert data["parts"]["machine"]["status"] == "done"
    for part in CPU_PARTS:
        assert data["parts"][part]["status"] == "skipped"
        assert "budget left" in data["parts"][part]["reason"]
    assert "skipped: " in proc.stdout and "budget left" in proc.stdout


def test_a_part_past_the_budget_is_stopped_and_keeps_what_it_wrote(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "bench"))
    report_module = importlib.import_module("device_report")
    report = report_module.Report(tmp_path, budget_s=report_module.process_age_s() + 0.5)

    def slow():
        report.data["slow"] = {"first": 1.0}
        time.sleep(30)
        return {"never": 0.0}

    t0 = time.monotonic()
    assert report.run("slow", 0.1, slow) is None
    assert time.monotonic() - t0 < 10
    data = json.loads((tmp_path / "device_report.json").read_text())
    assert data["parts"]["slow"]["status"] == "stopped" and data["slow"] == {"first": 1.0}
    assert report.run("later", 1.0, lambda: {}) is None  # the budget is spent: skipped
    assert report.data["parts"]["later"]["status"] == "skipped"


def test_the_wheels_are_the_versions_tested_here():
    """bench/device_wheels.sh pins every wheel it carries to its version in requirements/lock.txt (the one installed
    here, which `make test` checks), once each."""
    script = ROOT / "bench" / "device_wheels.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    out = subprocess.run(["bash", str(script)], cwd=ROOT, env=dict(os.environ, PRINT_PINS="1", PYTHON=sys.executable),
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    pins = dict(line.split("==") for line in out.stdout.split())
    assert {"torchrl", "tensordict", "gymnasium", "mujoco", "mujoco-core", "glfw"} <= set(pins)
    assert len(pins) == len(out.stdout.split()) == len({name.lower().replace("_", "-") for name in pins})
    for name, version in pins.items():
        assert importlib.metadata.version(name) == version, name
