"""bench/prior_cost.py: the mixture's and the SAC module's updates, built by the recipe, run on real collected
HalfCheetah-v5 frames and are timed part by part; bad input is refused by name."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "prior_cost.py"


def run(*args, check=True):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=check,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def test_the_kept_mixture_is_timed_against_the_module_alone_part_by_part():
    out = run("--reps", "1", "--frames", "1000", "--variant", "agent.fixed_values=skip").stdout
    assert "mixture (sac2_nn256, cpg; arbiter: True)" in out, out
    assert "variant (agent.fixed_values=skip): " in out and "x the mixture\n" in out, out  # timed beside it
    assert "SAC module alone:" in out and "x\n" in out, out
    for part in ["sample transitions", "sample sequences", "sample windows of 50", "BC targets",
                 "update sac2_nn256 (SACBCLoss)", "update cpg (ISReinforceLoss)", "update the arbiter"]:
        assert f"| {part}" in out, (part, out)


def test_overrides_reach_the_mixture_and_bad_reps_are_refused():
    out = run("--reps", "1", "--frames", "1000", "--", "agent.mixing_source=own").stdout
    assert "arbiter: False" in out and "update the arbiter" not in out and "sample windows" not in out, out
    bad = run("--reps", "0", check=False)
    assert bad.returncode != 0 and "--reps must be at least 1, got 0" in bad.stderr, bad.stderr
